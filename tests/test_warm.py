"""The kernel warm-up (``python -m fringescan.processing.warm``, run by ``scripts/setup.sh``)
compiles every variant a measurement uses: a scan and its processing afterwards add none.

A variant it missed is compiled inside the user's first scan, holding the GIL (the window
froze 140-300 ms at a time on a fresh install before the warm-up existed). Each case runs
in a fresh interpreter, so variants that earlier tests of this session compiled cannot
hide one the warm-up leaves out.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

_CHILD = r"""
import json, sys
from numba.core.registry import CPUDispatcher
from fringescan.app.cli import main
from fringescan.processing import _kernels
from fringescan.processing.warm import compile_kernels

def signatures():
    return {name: sorted(map(str, obj.signatures)) for name, obj in vars(_kernels).items()
            if isinstance(obj, CPUDispatcher)}

compile_kernels()
before = signatures()
out, protocol = sys.argv[1], sys.argv[2]
rc = [main(["scan", out, "--object", "sphere", "--views", "1", "--protocol", protocol,
            "--quiet"]), main(["process", out, "--quiet"])]
after = signatures()
new = {k: sorted(set(v) - set(before.get(k, []))) for k, v in after.items()
       if set(v) - set(before.get(k, []))}
print("RESULT " + json.dumps({"rc": rc, "new": new, "warmed": sorted(k for k in before
                                                                      if before[k])}))
"""


@pytest.mark.parametrize("protocol", ["demo", "thesis-sculpture", "fast-4step",
                                      "graycode-4step", "heterodyne-3f"])
def test_a_scan_and_its_processing_need_no_kernel_the_warm_up_left_out(tmp_path, protocol):
    run = subprocess.run([sys.executable, "-c", _CHILD, str(tmp_path / "s"), protocol],
                         capture_output=True, text=True, timeout=600)
    lines = [ln for ln in run.stdout.splitlines() if ln.startswith("RESULT ")]
    assert run.returncode == 0 and lines, run.stderr[-2000:]
    res = json.loads(lines[-1][len("RESULT "):])
    assert res["rc"] == [0, 0]
    assert {"phase_kernel", "clean_prepare_kernel", "temporal_unwrap_kernel"} <= set(
        res["warmed"])
    assert not res["new"], f"compiled during the scan, not by the warm-up: {res['new']}"
