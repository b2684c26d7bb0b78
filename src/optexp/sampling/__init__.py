"""Samplers (sec. 3.5).

* :class:`SampleSource` — the protocol the policy-gradient loop reads: ``collect(policy) ->
  Sample`` (an :class:`~optexp.data.UpdateBatch` plus step and episode counts),
  ``get_state``/``set_state`` and ``normalizer``. Satisfied by
  :class:`~optexp.sampling.gae.SinglePathGAE` (sec. 3.5.1 with GAE) and
  :class:`~optexp.sampling.vine.VineSampler` (sec. 3.5.2).
* :class:`SinglePathSampler` — the raw single-path simulator under ``SinglePathGAE``:
  ``collect(policy, n_steps) -> Batch``, time-major ``[T, N]`` steps.
  :class:`~optexp.sampling.ray_sampler.RaySampler` (``--backend ray``) has the same interface
  and gives the same batches from Ray actors (imported only when chosen: it needs Ray).
"""

from optexp.data import Batch
from optexp.sampling.protocol import SampleSource, check_source
from optexp.sampling.single_path import SinglePathSampler

__all__ = ["Batch", "SampleSource", "SinglePathSampler", "check_source"]
