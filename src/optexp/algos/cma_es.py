"""CMA-ES [HO96] over the flat policy parameters, through the ``cma`` package (thesis sec. 3.8.1).

``cma`` draws its samples from numpy's global random state; this module keeps that state as its
own (restored before and saved after every call), so other code cannot perturb a run and a run
cannot perturb other code. A checkpoint stores the fitness history, and resuming replays it
through a fresh ``CMAEvolutionStrategy`` with the same seed (``ask`` is deterministic given the
random state): no pickled objects are stored. The replay is checked against the stored mean.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from optexp.algos.base import PopulationStats, register
from optexp.algos.population import PopulationAlgorithm, PopulationOptions

FULL_COVARIANCE_MAX = 1500  # above this many parameters, a diagonal covariance (sep-CMA-ES)


@register("cma")
class CMAES(PopulationAlgorithm):
    """CMA-ES minimizing −R; ``policy`` holds the distribution mean."""

    options = (PopulationOptions,)

    def __init__(self, *, sigma0: float = 0.5, cma_seed: int = 1, **kw: Any) -> None:
        super().__init__(**kw)
        try:
            import cma
        except ImportError:
            raise ImportError(
                "the cma algorithm needs the cma package (an optexp dependency): pip install cma"
            ) from None
        self._cma = cma
        self.sigma0 = sigma0
        self.cma_seed = cma_seed
        self.x0 = self.mean()
        self.history: list[np.ndarray] = []
        self._pending: np.ndarray | None = None
        self._new_es()

    def _new_es(self) -> None:
        saved = np.random.get_state()
        opts = {"popsize": self.population, "seed": self.cma_seed, "verbose": -9}
        if self.x0.size > FULL_COVARIANCE_MAX:
            opts["CMA_diagonal"] = True  # sep-CMA: O(P) memory and time per sample
        self.es = self._cma.CMAEvolutionStrategy(self.x0, self.sigma0, opts)
        self.np_state = np.random.get_state()
        np.random.set_state(saved)

    @classmethod
    def options_from(cls, cfg: Any) -> dict[str, Any]:
        return {"sigma0": cfg.dfo_init_std, "cma_seed": cfg.seed + 1}  # cma: seed 0 = "random"

    def _ask(self) -> np.ndarray:
        saved = np.random.get_state()
        np.random.set_state(self.np_state)
        try:
            x = np.array(self.es.ask())
        finally:
            self.np_state = np.random.get_state()
            np.random.set_state(saved)
        return x

    def propose(self) -> np.ndarray:
        self._pending = self._ask()
        return self._pending

    def learn(self, thetas: np.ndarray, returns: np.ndarray) -> PopulationStats:
        self.es.tell(list(thetas), list(-returns))  # cma minimizes
        self.history.append(np.asarray(returns, dtype=np.float64).copy())
        self.set_mean(np.asarray(self.es.mean))
        std = float(self.es.sigma * np.mean(np.sqrt(self.es.sm.variances)))
        return PopulationStats.of(returns, search_std_mean=std)

    def state_dict(self) -> dict[str, Any]:
        s = super().state_dict()
        s["algo"]["x0"] = self.x0.copy()
        s["algo"]["history"] = np.array(self.history).reshape(len(self.history), -1)
        s["algo"]["es_mean"] = np.asarray(self.es.mean, dtype=np.float64).copy()
        return s

    def load_state_dict(self, s: dict[str, Any]) -> None:
        super().load_state_dict(s)
        self.x0 = np.array(s["algo"]["x0"], dtype=np.float64)
        self._new_es()
        self.history = []
        for returns in np.asarray(s["algo"]["history"]):
            thetas = self._ask()
            self.es.tell(list(thetas), list(-returns))
            self.history.append(np.array(returns))
        if not np.array_equal(np.asarray(self.es.mean), s["algo"]["es_mean"]):
            raise RuntimeError("CMA-ES replay did not reproduce the checkpoint's mean")
