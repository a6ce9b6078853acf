"""The editor's run thread: a result prepared for display off the GUI thread, kernels preloaded,
and the stall meter's accounting of CPU per thread.

Timings are never asserted here (``benchmarks/bench_gui_stall.py`` prints them).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest


@pytest.fixture
def editor(qtbot):
    from fringescan.app.graph_editor import GraphEditor

    ed = GraphEditor()
    qtbot.addWidget(ed)
    ed.show()
    qtbot.waitExposed(ed)
    yield ed
    ed.cancel()
    ed.wait(10000)


def _capture_chain(editor) -> str:
    cap = editor.add_node("device.virtual_capture",
                          params={"object": "sphere", "binning": "4", "protocol": "demo"})
    ph = editor.add_node("phase.phase_set")
    un = editor.add_node("unwrap.temporal")
    assert editor.connect_ports(f"{cap}.frames", f"{ph}.frames")
    assert editor.connect_ports(f"{ph}.phase_set", f"{un}.phase_set")
    return un


def test_prepare_result_runs_on_the_run_thread_with_the_results(editor, qtbot):
    un = _capture_chain(editor)
    seen = {}

    def prepare(results):
        seen["thread"] = threading.get_ident()
        phase = results[un]["absolute_phase"]["phase"]
        return int(np.isfinite(phase).sum())

    editor.prepare_result = prepare
    with qtbot.waitSignal(editor.run_finished, timeout=60000) as blocker:
        assert editor.run()
    qtbot.waitUntil(lambda: not editor.is_running, timeout=5000)
    phase = blocker.args[0][un]["absolute_phase"]["phase"]
    # the value the hook computed from the very results the signal delivers
    assert editor.last_prepared == int(np.isfinite(phase).sum()) > 0
    assert seen["thread"] != threading.get_ident()  # not the GUI thread


def test_a_failing_prepare_fails_the_run_by_name(editor, qtbot):
    _capture_chain(editor)

    def prepare(results):
        raise KeyError("points")

    editor.prepare_result = prepare
    failures = []
    editor.run_failed.connect(failures.append)
    with qtbot.waitSignal(editor.run_failed, timeout=60000):
        assert editor.run()
    qtbot.waitUntil(lambda: not editor.is_running, timeout=5000)
    assert failures == ["the run's result could not be prepared for display: "
                        "KeyError: 'points'"]
    assert editor.last_prepared is None


def test_preload_loads_only_what_the_disk_cache_holds():
    """After a kernel has run in this process, its cached signatures load without error; a
    preload never compiles (a stale cache lists nothing)."""
    from fringescan.app.graph_editor import preload_kernels
    from fringescan.processing import _kernels

    out = preload_kernels(pause_s=0.0)
    assert out["failed"] == 0
    n_cached = 0
    for name in vars(_kernels):
        disp = getattr(_kernels, name)
        cache = getattr(disp, "_cache", None)
        if cache is not None and hasattr(disp, "compile"):
            try:
                n_cached += len(cache._cache_file._load_index())
            except Exception:  # noqa: BLE001 - an unreadable index: nothing to preload
                pass
    assert out["signatures"] == n_cached


def test_stall_meter_charges_a_gil_holding_thread_not_the_gui_thread(qtbot):
    """A thread that holds the GIL for 0.3 s (one long C call: a pure-Python busy loop would
    let the GUI thread in every 5 ms) makes a stall of at least that long; the meter charges
    its CPU to that thread, not to the GUI thread."""
    from fringescan.app.stall_meter import StallMeter

    meter = StallMeter()
    meter.start()
    qtbot.wait(100)
    hold = 0.3

    def hog():
        # sum() over a long range runs in C without releasing the GIL
        t = time.perf_counter()
        n = 30_000_000
        while time.perf_counter() - t < hold:
            sum(range(n))

    held = threading.Event()
    seen = threading.Event()

    def hog_then_wait():
        hog()
        held.set()
        seen.wait(10)  # alive until the meter has ticked after the gap (named, not "ended")

    th = threading.Thread(target=hog_then_wait, name="gil-hog")
    th.start()
    while not held.is_set():
        qtbot.wait(10)
    qtbot.wait(50)
    meter.stop()
    seen.set()
    th.join(10)
    s = meter.summary()
    print(f"\nstall {meter.report()}; {meter.details()}")
    # one sum() call holds the GIL for its whole run: the gap is at least one call long
    assert s.gap > 0.05
    assert s.gap_cpu.get("gil-hog", 0.0) > s.gui_cpu
    assert s.others(1)[0][0] == "gil-hog"
