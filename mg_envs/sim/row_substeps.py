"""Per-row RK4 substep counts that follow the network: the check of every network change.

The env sizes its substep count n_sub once, on the initial network (:mod:`mg_envs.sim.substep`).
Every network a row moves to later (an event, a trip or reconnection, a configuration drawn at
reset) is checked here against the stiffness n_sub was sized for: within
:data:`mg_envs.sim.substep.CHANGE_SLACK` the row keeps n_sub, above it the row gets more substeps
(:func:`mg_envs.sim.substep.substeps_after_change`), and a count above
:data:`mg_envs.validate.MAX_SUBSTEPS` means the row is not stepped (the core ends its episode).
Counts are cached per network; the networks that are new at one reset or event step are checked
in one batch (:meth:`RowSubsteps.flush`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from mg_envs.sim.physics import DroopParams
from mg_envs.scenarios.schedule import NetworkConfig
from mg_envs.grids.sparse_network import SparseNetwork
from mg_envs.sim.substep import (
    CHANGE_SLACK, CHANGE_TOL, StiffnessModel, fastest_eigenvalue_sparse, fastest_eigenvalues,
    sized_stiffness, substeps_after_change,
)

#: Dense networks up to this many inverters are checked with the linear Jacobian model
#: (:class:`mg_envs.sim.substep.StiffnessModel`, 2 n^2 + 1 Jacobians at the first check); larger ones
#: take one finite-difference Jacobian per new network.
STIFFNESS_MODEL_MAX_INVERTERS = 16
#: Networks whose substep count is remembered.
CACHE_SIZE = 512


class RowSubsteps:
    """The substep count of every row (``row_sub``, (n_envs,) int64, updated in place).

    Args:
        n_envs, n_sub, dt_s: rows, the env's substep count and control period (s).
        params, phasor, sparse: the droop parameters, the physics and the network kind.
        v_ref_v: the largest V_ref (V), for the eigenvalue rule's voltage level.
        network: ``config -> cached network`` (the core's network lookup).
        initial: the initial network configuration n_sub was sized on.
        lam_sized: |lambda_max| (1/s) that n_sub was sized for (automatic substep), or None
            (a substep given by the user: sized on ``initial`` at the first check).
    """

    def __init__(self, n_envs: int, n_sub: int, dt_s: float, params: DroopParams, phasor: bool, sparse: bool,
                 v_ref_v: float, network: Callable[[NetworkConfig], tuple], initial: NetworkConfig,
                 lam_sized: float | None):
        self.row_sub = np.full(n_envs, n_sub, dtype=np.int64)
        #: whether any row's count differs from n_sub (those rows are stepped again, apart)
        self.uneven = False
        #: (network key, rows, network) of the changes not yet checked
        self.pending: list[tuple[bytes, np.ndarray, tuple]] = []
        self.n_sub, self.dt_s, self.params, self.phasor, self.sparse = n_sub, dt_s, params, phasor, sparse
        self.v_ref_v, self.network, self.initial = v_ref_v, network, initial
        self.lam_sized = lam_sized
        self._cache: dict[bytes, int] = {}
        self._model: StiffnessModel | None = None

    def stiffness(self, hits: list) -> np.ndarray:
        """|lambda_max| (1/s) of cached networks ``hits``, (len(hits),); where a Gershgorin bound
        already shows the network within the slack, that bound (see :class:`StiffnessModel`)."""
        if self.sparse:
            return np.array([self._sparse(h[0]) for h in hits])
        n = hits[0][0].shape[0]
        if n > STIFFNESS_MODEL_MAX_INVERTERS:  # a large dense network: one at a time
            return np.array([fastest_eigenvalues(h[0][None], h[1][None], self.params, self.phasor)[0] for h in hits])
        if self._model is None:
            ref = self.network(self.initial)
            self._model = StiffnessModel(n, self.params, self.phasor, (ref[0], ref[1]))
        enough = 0.0 if self.lam_sized is None else CHANGE_SLACK * self.lam_sized
        return self._model(np.stack([h[0] for h in hits]), np.stack([h[1] for h in hits]), enough)

    def _sparse(self, net: SparseNetwork) -> float:
        try:
            return fastest_eigenvalue_sparse(net, self.params, self.phasor, tol=CHANGE_TOL)
        except RuntimeError:  # ARPACK did not converge: no estimate, so no step (the episode ends)
            return math.inf

    def adapt(self, rows, config: NetworkConfig, hit) -> None:
        """``rows`` move to the network ``hit`` of ``config``: set their count now if the network was
        seen before, else at the next :meth:`flush` (after the reset or the events of this step)."""
        key = config.network_key()
        n = self._cache.get(key)
        if n is None:
            self.pending.append((key, np.atleast_1d(rows), hit))
            return
        self.row_sub[rows] = n
        self.uneven = bool((self.row_sub != self.n_sub).any())

    def flush(self) -> None:
        """Check the pending networks (one batch) and set their rows' counts."""
        pending, self.pending = self.pending, []
        new = {key: hit for key, _, hit in pending if key not in self._cache}
        if self.lam_sized is None:  # a substep given by the user: sized on the initial network
            lam0 = float(self.stiffness([self.network(self.initial)])[0])
            self.lam_sized = sized_stiffness(lam0, self.n_sub, self.dt_s, self.v_ref_v, False)
        if new:
            for key, lam in zip(new, self.stiffness(list(new.values())).tolist()):
                self._cache[key] = substeps_after_change(self.n_sub, lam, self.lam_sized)
            while len(self._cache) > CACHE_SIZE:
                self._cache.pop(next(iter(self._cache)))
        for key, rows, _ in pending:
            self.row_sub[rows] = self._cache.get(key, self.n_sub)
        self.uneven = bool((self.row_sub != self.n_sub).any())
