"""Parameters (plain tensors) inside a trace: the ways their values leave autograd.

A parameter is not a :class:`~optexp.scg.tracked.Tracked` tensor, so torch does not dispatch
its ops to ``__torch_function__``. While a trace is active the wrappers that :func:`install`
puts on ``torch.Tensor`` and ``torch.distributions.Distribution`` catch the few ways a
parameter's value can leave autograd without a word:

* ``Tensor.detach()`` of a tensor that requires grad: the result carries a ``detached`` hazard,
  refused where it reaches a sink (:func:`optexp.scg.tracked.check_sink`);
* ``.item()``, ``.tolist()``, ``.numpy()``, ``float()``, ``int()`` of such a tensor (a number
  built into a cost or a distribution would miss its gradient): a :class:`TraceError` at once,
  unless torch's own code makes the call;
* ``Distribution.sample()`` of a distribution built from such tensors, outside ``scg.sample``
  (a forgotten ``scg.sample``): the draw carries a ``detached`` hazard.

Outside a trace each wrapper costs one context-variable lookup and changes nothing.
"""

from __future__ import annotations

import functools
import threading
from typing import Any

import torch
from torch import Tensor
from torch.distributions import Distribution

from .errors import TraceError
from .tracked import (
    CURRENT,
    Hazard,
    TraceState,
    Tracked,
    _wrap_new,
    called_from_torch,
    collect,
    plain,
    wrap,
)

__all__ = ["install", "release"]

_EMPTY: frozenset = frozenset()
_PATCH_LOCK = threading.Lock()
_INSTALLED = False
_TENSOR_ESCAPES = ("item", "tolist", "numpy", "__float__", "__int__")
_ORIG_DETACH = Tensor.detach
_ORIG_DIST_INIT = Distribution.__init__
_NO_SHAPE = torch.Size()


def _active() -> TraceState | None:
    st = CURRENT.get()
    return None if st is None or st.suspended else st


def _patched_detach(self: Tensor) -> Tensor:
    out = _ORIG_DETACH(self)
    if isinstance(self, Tracked) or not self.requires_grad or _active() is None:
        return out
    return _wrap_new(
        out, _EMPTY, (Hazard(kind="detached", op="Tensor.detach", targets=(self,)),), _EMPTY
    )


_patched_detach.__name__ = "detach"  # the name __torch_function__ sees for tracked values


def _escape(name: str) -> Any:
    orig = getattr(Tensor, name)

    def escape(self: Tensor, *args: Any, **kwargs: Any) -> Any:
        if (
            self.requires_grad
            and not isinstance(self, Tracked)
            and _active() is not None
            and not called_from_torch(2)
        ):
            raise TraceError(
                f"Tensor.{name.strip('_')}() of a tensor of shape {list(self.shape)} that"
                " requires grad, inside a trace: a cost or distribution built from the number"
                " would miss its gradient; use the tensor itself (t * x**2, not t.item() * x**2)"
                " or move the call out of the trace"
            )
        return orig(self, *args, **kwargs)

    escape.__name__ = name
    return escape


def _unrecorded_sample(dist: Distribution, sample_shape: Any = _NO_SHAPE) -> Tensor:
    out = type(dist).sample(dist, sample_shape)
    if _active() is None:
        return out
    op = f"{type(dist).__name__}.sample()"
    prov, haz, pool = collect(out, CURRENT.get())
    return wrap(
        plain(out), prov, (Hazard(kind="detached", op=op + " outside scg.sample"), *haz), pool
    )


def _patched_dist_init(self: Distribution, *args: Any, **kwargs: Any) -> None:
    _ORIG_DIST_INIT(self, *args, **kwargs)
    st = _active()
    if st is None:
        return
    for v in vars(self).values():
        if isinstance(v, Tensor) and v.requires_grad:
            # dist.sample() outside scg.sample would cut the gradient of these parameters
            self.sample = functools.partial(_unrecorded_sample, self)  # type: ignore[method-assign]
            st.patched.append(self)  # the cycle dist -> sample -> dist is cut at the trace's end
            return


def release(st: TraceState) -> None:
    """At the end of a trace: give the patched distributions their own ``sample`` back."""
    for d in st.patched:
        d.__dict__.pop("sample", None)
    st.patched.clear()


def install() -> None:
    """Route parameters' ways out of autograd through the checks above (once per process).

    Installed by the first ``scg.trace()`` and left in place: patching ``torch.Tensor`` on every
    trace costs more than the trace (changing dunder slots of a class with many subclasses).
    Outside a trace each wrapper costs one context-variable lookup and changes nothing.
    """
    global _INSTALLED
    if _INSTALLED:
        return
    with _PATCH_LOCK:
        if _INSTALLED:
            return
        Tensor.detach = _patched_detach  # type: ignore[assignment]
        for name in _TENSOR_ESCAPES:
            setattr(Tensor, name, _escape(name))
        Distribution.__init__ = _patched_dist_init  # type: ignore[method-assign]
        _INSTALLED = True
