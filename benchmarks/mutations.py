"""Do the deformation tests catch a broken solver? Each mutation breaks one part of
`slipdiff/deform.py` in a copy of the package; the solver tests run against the copy, and every test
that still passes is listed. Last line: one JSON object.

Mutations (issue 15, item 5):
- iterations_0: the local/global loop never runs (rest, with the handles at their targets);
- local_identity: every local transform is the identity (no rotation, scale or stretch);
- projection_off: no vertex is pulled onto its region's primitive (plain ARAP with handles).

Run: python benchmarks/mutations.py [pytest selection ...]   (default: tests/test_deform.py)
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MUTATIONS = {
    "iterations_0": [("for it in range(iterations):", "for it in range(0):")],
    "local_identity": [("        b = self._arap_rhs(columns, b0)\n",
                        "        columns = torch.eye(3, dtype=x.dtype, device=x.device)[:, None, None, :].expand(3, *x.shape[:2], 3)\n"
                        "        b0 = 0.5 * self.spoke[:, None, :].expand(x.shape)\n"
                        "        b = self._arap_rhs(columns, b0)\n")],
    "projection_off": [("proj, turns = self._projections(pred, q, turns, steps)\n"
                        "        return self._global(b, proj, t, self.factor, self.coupling), (q, turns)",
                        "return pred, (q, turns)")],
}


def mutated_package(name: str, into: Path) -> Path:
    """A copy of slipdiff/ under `into` with the mutation applied (each replaced text must occur once)."""
    shutil.copytree(ROOT / "slipdiff", into / "slipdiff", ignore=shutil.ignore_patterns("__pycache__"))
    source = into / "slipdiff" / "deform.py"
    text = source.read_text()
    for old, new in MUTATIONS[name]:
        if text.count(old) != 1:
            raise SystemExit(f"mutation {name}: the text it replaces is not in deform.py once; update MUTATIONS")
        text = text.replace(old, new)
    source.write_text(text)
    return into


def run_tests(package: Path, selection: list[str]) -> dict:
    """pytest on `selection` with the package at `package` first on the path: passed and failed test ids."""
    # the copy goes first on sys.path, before the checkout (python -m would put the checkout first)
    run = (f"import sys; sys.path.insert(0, {str(package)!r}); import pytest, slipdiff; "
           f"assert slipdiff.__file__.startswith({str(package)!r}); "
           f"sys.exit(pytest.main(['-q', '-rA', '-p', 'no:cacheprovider', *{selection!r}]))")
    proc = subprocess.run([sys.executable, "-c", run], cwd=ROOT, capture_output=True, text=True)
    if "passed" not in proc.stdout and "failed" not in proc.stdout:
        raise SystemExit(f"the tests did not run:\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}")
    outcome = {kind: re.findall(rf"^{kind.upper()} (\S+)", proc.stdout, re.M) for kind in ("passed", "failed")}
    return {"passed": outcome["passed"], "failed": len(outcome["failed"])}


if __name__ == "__main__":
    selection = sys.argv[1:] or ["tests/test_deform.py"]
    result = {}
    for name in MUTATIONS:
        with tempfile.TemporaryDirectory() as tmp:
            result[name] = run_tests(mutated_package(name, Path(tmp)), selection)
        print(name, json.dumps(result[name]), flush=True)
    print(json.dumps(result))
