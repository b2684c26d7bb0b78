"""Plain torch code outside a trace is untouched by the tracer's parameter wrappers.

The first ``scg.trace()`` installs wrappers on ``Tensor.detach`` / ``.item()`` / ``.tolist()`` /
``.numpy()`` / ``float()`` / ``int()`` and ``Distribution.__init__`` and leaves them in place
(removing them after every trace costs more than the trace: ``docs/scg.md``). Outside a trace —
after it, or in another thread while one runs — they must return what torch returns, with no
warning, no error and no trace marks.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import warnings

import torch
from torch.distributions import Categorical, Normal

from optexp import scg
from optexp.scg.tracked import Tracked

_PROGRAM = textwrap.dedent(
    """
    import json, warnings
    import torch
    from torch.distributions import Bernoulli, Normal
    warnings.simplefilter("error")

    def plain_code():
        torch.manual_seed(0)
        t = torch.tensor([0.25, -1.5, 3.0], requires_grad=True)
        d = t.detach()
        out = {
            "detach_type": type(d).__name__, "detach_grad": d.requires_grad,
            "shares": d.data_ptr() == t.data_ptr(), "item": t[0].item(),
            "float": float(t[1].detach()), "int": int(t[2].detach()), "tolist": t.tolist(),
            "numpy": t.detach().numpy().tolist(),
            "normal": Normal(t, 1.0).sample().tolist(),
            "bern": Bernoulli(logits=t).sample((2,)).tolist(),
        }
        y = (t * 2).sum()
        y.backward()
        out["grad"] = t.grad.tolist()
        return out

    before = plain_code()
    if PATCH:
        from optexp import scg
        with scg.trace() as tr:
            x = scg.sample("x", Normal(torch.zeros(3, requires_grad=True), 1.0))
            scg.cost("c", x**2)
        tr.surrogate().backward()
    print(json.dumps([before, plain_code()]))
    """
)


def _run(patch: bool) -> list:
    import json

    src = f"PATCH = {patch}\n" + _PROGRAM
    out = subprocess.run(
        [sys.executable, "-c", src], capture_output=True, text=True, check=True, timeout=120
    )
    return json.loads(out.stdout)


def test_plain_code_after_a_trace_gives_torchs_results() -> None:
    before, after = _run(True)
    assert after == before  # same values, types, RNG stream; warnings are errors in the program
    assert before["detach_type"] == "Tensor" and before["detach_grad"] is False
    assert before["shares"] is True


def test_distribution_built_in_a_trace_is_restored_after_it() -> None:
    lg = torch.zeros(4, requires_grad=True)
    with scg.trace():
        d = Categorical(logits=lg)  # patched: d.sample() here would be refused at a sink
        assert "sample" in vars(d)
        a = scg.sample("a", d)
        scg.cost("c", (a == 1).float())
    assert "sample" not in vars(d)  # its own method again
    torch.manual_seed(3)
    s1 = d.sample((5,))
    torch.manual_seed(3)
    s2 = Categorical(logits=lg).sample((5,))
    assert type(s1) is torch.Tensor and torch.equal(s1, s2)


def test_other_threads_run_plain_code_during_a_trace() -> None:
    t = torch.tensor([1.5, 2.0], requires_grad=True)
    results: dict[str, object] = {}
    started, release = threading.Event(), threading.Event()

    def other() -> None:
        started.wait(10)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                d = t.detach()
                results["detach"] = (type(d), d.requires_grad)
                results["item"] = t[0].item()
                results["sample"] = type(Normal(t, 1.0).sample())
            except Exception as e:  # reported below
                results["error"] = repr(e)
        release.set()

    th = threading.Thread(target=other)
    th.start()
    with scg.trace() as tr:
        x = scg.sample("x", Normal(t, 1.0), reparam=True)
        started.set()
        assert release.wait(10)
        scg.cost("c", (x**2).sum(-1))
    th.join(10)
    assert "error" not in results, results
    assert results == {"detach": (torch.Tensor, False), "item": 1.5, "sample": torch.Tensor}
    assert not isinstance(t.detach(), Tracked)
    tr.surrogate().backward()
