"""The kernel warm-up (``python -m fringescan.processing.warm``, run by ``scripts/setup.sh``)
compiles every variant a measurement uses: a scan and its processing afterwards add none.

A variant it missed is compiled inside the user's first scan, holding the GIL (the window
froze 140-300 ms at a time on a fresh install before the warm-up existed).
"""

from __future__ import annotations

import pytest

from fringescan.app.cli import main


def _kernel_signatures() -> dict[str, set]:
    from numba.core.registry import CPUDispatcher

    from fringescan.processing import _kernels

    return {name: set(map(str, obj.signatures)) for name, obj in vars(_kernels).items()
            if isinstance(obj, CPUDispatcher)}


@pytest.mark.parametrize("protocol", ["demo", "thesis-sculpture", "fast-4step",
                                      "graycode-4step", "heterodyne-3f"])
def test_a_scan_and_its_processing_need_no_kernel_the_warm_up_left_out(tmp_path, protocol):
    from fringescan.processing.warm import compile_kernels

    compile_kernels()
    before = _kernel_signatures()
    assert before["phase_kernel"] and before["clean_prepare_kernel"]
    out = tmp_path / "s"
    assert main(["scan", str(out), "--object", "sphere", "--views", "1", "--protocol", protocol,
                 "--quiet"]) == 0
    assert main(["process", str(out), "--quiet"]) == 0
    after = _kernel_signatures()
    new = {k: sorted(after[k] - before.get(k, set())) for k in after
           if after[k] - before.get(k, set())}
    assert not new, f"compiled during the scan, not by the warm-up: {new}"
