"""The grad study's cost and its compiled evaluation (`sweeps/grad.py`): one run's cost,
the batched cost with each run's rule structure, and the `Evaluator` that runs the
study's chunks through a value-and-gradient and a forward compiled once each.
"""

import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from gcjax import autodiff, loop
from plants_jax.wind import WindParams
from sweeps import controller_kinds, execution, studies


def cost_of(trace: loop.Trace, dt: float, kind: str, weight: float) -> jax.Array:
    """One run's cost, summed over channels (rmse: averaged)."""
    ise = jnp.sum(trace.sum_e2) * dt
    if kind == "ise":
        return ise
    if kind == "rmse":
        return jnp.mean(jnp.sqrt(trace.sum_e2 / trace.n_steps))
    return ise + weight * jnp.sum(trace.sum_u2) * dt


def make_batch_eval(
    setup: studies.Setup,
    ents: list[studies.ParamPath],
    sim: loop.Simulator,
    cost_kind: str,
    weight: float,
    wind_params: WindParams,
) -> Callable[..., tuple[jax.Array, dict[str, jax.Array]]]:
    """`batch_eval(θ, runs, shared) -> (Σ weight · cost, per-run structure)`.

    The structure (recorded rule counts and saturation flags; for the G-controller its
    counters and final rule slots: active mask and win counts) tells whether the
    discrete decisions of two runs were the same; the gradient ignores it.
    """
    with_rules = controller_kinds.REGISTRY[setup.kind].learns

    def one(theta, ref, key, shared):
        pp, cp, noise = shared
        sc = loop.Scenario(ref, wind_params, key, noise)
        pp, cp, sc = studies.apply_paths(ents, theta, pp, cp, sc)
        tr = sim(pp, cp, sc)
        sig = {"n_rules": tr.n_rules, "saturated": tr.saturated}
        if with_rules:
            st = tr.ctrl_state
            sig.update(
                counters=jnp.stack([getattr(st, c) for c in studies.G_COUNTERS], -1),
                active=st.active,
                count=st.count,
            )
        return cost_of(tr, setup.dt, cost_kind, weight), sig

    def batch_eval(theta, batch, shared):
        c, sig = jax.vmap(one, in_axes=(None, 0, 0, None))(
            theta, batch["ref"], batch["key"], shared
        )
        return jnp.sum(batch["weight"] * c), sig

    return batch_eval


class Evaluator:
    """The study's runs in fixed-size chunks (padded, weight 0) through two functions
    compiled once: value-and-gradient of the summed cost, and the forward (summed cost
    and per-run structure). Sums over chunks are divided by the number of runs."""

    def __init__(
        self, batch_eval, runs, shared, chunk_size, dtype, n_params, forward=True, mode="reverse"
    ):
        n = execution.n_rows_of(runs)
        n_dev = jax.device_count()
        c = min(int(chunk_size), n) * n_dev  # rows per device x devices
        self.n, self.n_chunks = n, int(math.ceil(n / c))
        padded = execution.pad_rows(runs, self.n_chunks * c)
        padded["weight"] = (np.arange(self.n_chunks * c) < n).astype(dtype)
        mesh = execution.batch_mesh()
        row = NamedSharding(mesh, PartitionSpec("batch"))
        self.rep = NamedSharding(mesh, PartitionSpec())
        self.dtype, self.mode = dtype, mode
        first = execution.rows(padded, 0, c)
        ex = (
            jax.ShapeDtypeStruct((n_params,), dtype, sharding=self.rep),
            execution.abstract(first, row),
            execution.abstract(shared, self.rep),
        )
        self.vg, self.vg_count, self.t_compile_grad = execution.compile_once(
            autodiff.value_and_grad(lambda *a: batch_eval(*a)[0], mode),
            ex,
            (self.rep, row, self.rep),
            self.rep,
            name="grad",
        )
        self.fwd, self.fwd_count, self.t_compile_fwd = None, execution.TraceCounter(), 0.0
        if forward:
            self.fwd, self.fwd_count, self.t_compile_fwd = execution.compile_once(
                batch_eval, ex, (self.rep, row, self.rep), (self.rep, row), name="forward"
            )
        self.chunks = [
            jax.tree_util.tree_map(
                lambda x: execution.to_global(x, row), execution.rows(padded, i * c, (i + 1) * c)
            )
            for i in range(self.n_chunks)
        ]
        self.shared = jax.tree_util.tree_map(lambda x: execution.to_global(x, self.rep), shared)

    def _theta(self, theta):
        return execution.to_global(np.asarray(theta, self.dtype), self.rep)

    def value_and_grad(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        th = self._theta(theta)
        outs = [self.vg(th, ch, self.shared) for ch in self.chunks]
        outs = execution.to_host(outs)
        value = sum(float(v) for v, _ in outs) / self.n
        return value, np.sum([g for _, g in outs], axis=0) / self.n

    def forward(self, theta: np.ndarray) -> tuple[float, dict[str, np.ndarray]]:
        th = self._theta(theta)
        outs = execution.to_host([self.fwd(th, ch, self.shared) for ch in self.chunks])
        value = sum(float(v) for v, _ in outs) / self.n
        sig = {k: np.concatenate([s[k] for _, s in outs])[: self.n] for k in outs[0][1]}
        return value, sig
