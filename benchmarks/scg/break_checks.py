"""Break each issue-22 check once and watch its test fail (a mutation check of the tests).

Each entry replaces one line of a check by a no-op, runs the tests that guard it, and restores
the file. Every line must print "FAILS (good)". Run: ``python benchmarks/scg/break_checks.py
[name ...]`` (about 20 pytest runs of a few seconds each).
"""

import os
import subprocess
import sys

R = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..") + os.sep
T = "tests/scg/test_scg_no_silent_gradient.py"
breaks = [
    (
        "detached sink",
        "src/optexp/scg/tracked.py",
        'if h.kind == "detached":',
        "if False:",
        "detached_pathwise or forgotten or round_trips",
    ),
    ("nan sink", "src/optexp/scg/tracked.py", 'if h.kind == "nan":', "if False:", "nan_masked"),
    (
        "step sink",
        "src/optexp/scg/tracked.py",
        "            if lost:\n                raise Condition1Error(",
        "            if False:\n                raise Condition1Error(",
        "step_of or integer_valued",
    ),
    (
        "zero fns",
        "src/optexp/scg/gradcheck.py",
        "ZERO_GRAD_FNS: frozenset[type] = _zero_grad_fns()",
        "ZERO_GRAD_FNS: frozenset[type] = frozenset()",
        "integer_valued",
    ),
    (
        "pooled qhat",
        "src/optexp/scg/record.py",
        "if c not in rec.pooled_costs",
        "if True",
        "batch_level or coupled or normalized",
    ),
    (
        "pooled dice",
        "src/optexp/scg/surrogate.py",
        "if c in rec.pooled_costs:  # a batch-level cost",
        "if False:  # a batch-level cost",
        "dice_and_ratio",
    ),
    (
        "explicit mixing",
        "src/optexp/scg/execute.py",
        "        rec.check_mixing(out)\n",
        "",
        "explicit_graph_refuses",
    ),
    (
        "loo pooled",
        "src/optexp/scg/surrogate.py",
        "if rec.pooled_costs and isinstance(rec.baseline, BatchAverage):",
        "if False:",
        "leave_one_out",
    ),
    (
        "shared trunk",
        "src/optexp/scg/surrogate.py",
        "    if not todo:\n        return\n",
        "    return\n",
        "sharing_the_policy",
    ),
    (
        "support",
        "src/optexp/scg/gradcheck.py",
        "    if bound:\n        raise NodeSpecError(",
        "    if False:\n        raise NodeSpecError(",
        "parameter_dependent_support",
    ),
    (
        "versions",
        "src/optexp/scg/record.py",
        "            if t._version != version:",
        "            if False:",
        "in_place_write_into_a_recorded or writing_into_an_earlier",
    ),
    (
        "recorded write",
        "src/optexp/scg/tracked.py",
        "            if what is not None and not called_from_torch():",
        "            if False:",
        "in_place_write_into_a_sample or in_place_write_into_a_recorded",
    ),
    (
        "protected",
        "src/optexp/scg/gradcheck.py",
        "            if other is not None and name not in",
        "            if False and name not in",
        "writing_into_an_earlier",
    ),
    (
        "no grad",
        "src/optexp/scg/surrogate.py",
        "    if torch.is_grad_enabled() and not loss.requires_grad:",
        "    if False:",
        "without_parameters",
    ),
    (
        "deepcopy",
        "src/optexp/scg/tracked.py",
        'if name == "__deepcopy__":',
        "if False:",
        "deepcopy",
    ),
    (
        "time reach",
        "src/optexp/scg/trace.py",
        '        if lost:\n            raise TraceError(\n                f"pathwise samples',
        '        if False:\n            raise TraceError(\n                f"pathwise samples',
        "numpy_round_trip",
    ),
    (
        "detached escape",
        "src/optexp/scg/tracked.py",
        "        if lost is not None and not called_from_torch():",
        "        if False:",
        "numpy_round_trip or round_trips",
    ),
    (
        "param escape",
        "src/optexp/scg/params.py",
        "            self.requires_grad\n            and not isinstance(self, Tracked)",
        "            False\n            and not isinstance(self, Tracked)",
        "round_trips",
    ),
    (
        "dist patch",
        "src/optexp/scg/params.py",
        "            self.sample = functools.partial(",
        "            0 and functools.partial(",
        "forgotten",
    ),
    (
        "detach patch",
        "src/optexp/scg/params.py",
        "    if isinstance(self, Tracked) or not self.requires_grad or _active() is None:",
        "    if True:",
        "round_trips",
    ),
    (
        "no_grad hazard",
        "src/optexp/scg/tracked.py",
        "    if not torch.is_grad_enabled():\n        return _merge(",
        "    if False:\n        return _merge(",
        "round_trips",
    ),
    (
        "check_parents op",
        "src/optexp/scg/gradcheck.py",
        'via = f", at op {ops[0]!r}" if ops else ""',
        'via = ""',
        "integer_valued",
    ),
    # the fast paths of round 2 must not skip a check that is needed
    (
        "sample fast path",
        "src/optexp/scg/trace.py",
        "        if any(isinstance(p, Tracked) for p in params):",
        "        if False:",
        "step_of or forgotten",
    ),
    (
        "cost fast path",
        "src/optexp/scg/trace.py",
        '        if isinstance(value, Tracked) and value.__dict__.get("_scg_haz"):',
        "        if False:",
        "detached_pathwise or step_of",
    ),
    (
        "hazard fast path",
        "src/optexp/scg/tracked.py",
        "                    or not out.requires_grad\n",
        "                    or False\n",
        "step_of or integer_valued",
    ),
    (
        "lazy recorded",
        "src/optexp/scg/tracked.py",
        "                    self.recorded[_storage_key(x)] = what",
        "                    pass",
        "in_place_write_into_a_sample or in_place_write_into_a_recorded",
    ),
]
only = sys.argv[1:]
for name, f, old, new, k in breaks:
    if only and name not in only:
        continue
    p = R + f
    with open(p) as fh:
        src = fh.read()
    assert old in src, (name, old)
    with open(p, "w") as fh:
        fh.write(src.replace(old, new, 1))
    try:
        r = subprocess.run(
            [sys.executable, "-m", "pytest", T, "-q", "-x", "-k", k, "-p", "no:cacheprovider"],
            cwd=R,
            capture_output=True,
            text=True,
            env={**os.environ, "PYTHONPATH": R + "src"},
        )
        last = r.stdout.strip().splitlines()[-1]
        print(
            f"{name:18s} -> {'FAILS (good)' if r.returncode else 'PASSES (BAD)'}: {last}",
            flush=True,
        )
    finally:
        with open(p, "w") as fh:
            fh.write(src)
