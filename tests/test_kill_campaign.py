"""Issue 11's randomised kill campaign, short and seeded: scan, process, stitch, mesh and three
exports each SIGKILLed at random moments (at least 30 kills), every file checked to be the old
one or a complete new one, and the finished session compared with an uninterrupted one.

The logic lives in ``benchmarks/kill_campaign.py`` (one copy; the benchmark runs it longer and
prints the table); this test loads it by path. Chain 0 builds a new session; chain 1 first
writes an old model with other parameters, so the killed commands replace files that differ
from the new ones.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve()


def _campaign_module():
    path = HERE.parents[1] / "benchmarks" / "kill_campaign.py"
    spec = importlib.util.spec_from_file_location("fringescan_kill_campaign", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the class is made
    spec.loader.exec_module(mod)
    return mod


def test_parse_ply_refuses_a_truncated_or_padded_file():
    """The checker itself: a cut or padded PLY is not taken for a complete one."""
    import numpy as np

    from fringescan.processing.export import ply_bytes
    from fringescan.processing.meshing import Mesh

    kc = _campaign_module()
    raw = ply_bytes(Mesh(np.eye(3), np.array([[0, 1, 2]])))
    assert kc.parse_ply(raw)["face"]["i"].tolist() == [[0, 1, 2]]
    for bad in (raw[:-1], raw + b"\0", raw[: raw.find(b"end_header")]):
        with pytest.raises(ValueError):
            kc.parse_ply(bad)
    assert kc._prefix_of(raw[:-5], raw) and not kc._prefix_of(raw, raw)


@pytest.mark.slow
def test_randomised_kill_campaign_loses_and_tears_nothing(tmp_path):
    kc = _campaign_module()
    c = kc.run_campaign(tmp_path, chains=2, kills_per_step=3, seed=0)
    report = kc.report(c)
    print(report)  # the figures, shown with -s or on failure
    killed = [k for k in c.kills if k.killed]
    assert len(killed) >= 30, report
    assert {k.step for k in killed} == set(kc.STEPS), report
    torn = [t for k in c.kills for t in k.check["torn"]]
    assert torn == [], report
    # what the kills left is repaired by a reader's recover() and the stray cleaner
    assert [s for k in c.kills for s in k.check["strays_left"]] == [], report
    # every command completes after its kills, at the first rerun
    assert all(d["rc"] == 0 and d["runs"] == 1 for d in c.completions), report
    assert [k for k in c.kills if not k.killed and k.rc != 0] == [], report
    for f in c.finals:
        assert f["frames_identical"] == f["frames"] == 28, report
        assert f["clouds_identical"] == f["clouds"] == 2, report
        assert f["manifest_equal"], report
        assert f["pose_difference"] <= kc.POSE_TOL, report
        assert f["mesh_matches"], report  # up to Poisson's run-to-run noise (mesh_matches)
        assert f["exports_present"] and f["model_problems"] == [], report
        assert f["unexpected_files"] == [], report
        assert f["hidden_left"] == [], report  # no lock, journal or temporary survives
    # (a complete new mesh unlike the reference, k.check["differs"], is reported, not failed:
    # Poisson is not bit-deterministic; the finished mesh is held to the tolerance above)
