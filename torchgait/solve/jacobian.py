"""Column-compressed Jacobians of functions of a GaitProblem's evaluation.

A residual vector F(x) = outer(problem.evaluate(x)) goes through three stages:

    x  ->  q, qd, qdd at the samples, stage durations, sample times   (splines: cheap)
       ->  the body quantities at the samples (BodyPieces)            (kinematics and
                                                                        dynamics: costly)
       ->  F                                                          (constraints, cost)

and its Jacobian along K seed directions (the column colours of solve/coloring.py, or unit
vectors for a dense Jacobian) can be formed three ways, equal to rounding:

- "direct": functorch's forward mode (`torch.func.jvp`, vmapped over the K seeds) through
  the whole of F. On these small tensors the functorch layers cost about 0.1 ms per
  operator, so it is overhead-bound.
- "colours": the ends by functorch's forward mode along the K seeds, the body by the
  written-out forward mode (`GaitProblem.body_jvp`: kinematics_jvp and igf_wrench_jvp,
  plain tensor operations with the K tangents as a leading dimension).
- "pointwise" (the default): as "colours", but the body's derivatives are taken by each of
  the D coordinates q_j, qd_j, qdd_j set at every sample at once (3 D tangents, whatever
  K), which is exact because the body quantities at a sample depend on the coordinates at
  that sample only; a qd tangent leaves the positions untouched and a qdd tangent the
  velocities too, so those pass through only part of the kinematics. The seeds' tangents
  of the body are then contracted from these, one variant at a time (BLAS picks kernels by
  the operands' shapes, and a variant's Jacobian must not depend on its batch).

On the level walk (B = 1, 134 colours, 2 cores) the three take about 280 / 170 / 125 ms.
"""

from __future__ import annotations

import torch

MODES = ("pointwise", "colours", "direct")


def compressed_jacobian(problem, x: torch.Tensor, seeds: torch.Tensor, outer,
                        mode: str = "pointwise") -> tuple[torch.Tensor, torch.Tensor]:
    """F = outer(problem.evaluate(x)) and its directional derivatives along the seeds.

    Args:
        problem: a GaitProblem with B variants.
        x: (B, n) design vectors.
        seeds: (K, n) directions, the same for every variant.
        outer: Evaluation -> (B, M) tensor; pure (no data-dependent control flow on values
            that carry a tangent).
        mode: one of MODES (module docstring).
    Returns:
        F (B, M) and Jc (K, B, M), Jc[k, b] = dF_b/dx_b . seeds[k].
    """
    if mode not in MODES:
        raise ValueError(f"mode = {mode!r}: allowed {', '.join(map(repr, MODES))}")
    jvp, vmap = torch.func.jvp, torch.func.vmap
    if mode == "direct":
        fun = lambda z: outer(problem.evaluate(z))  # noqa: E731
        return vmap(lambda t: jvp(fun, (x,), (t.expand_as(x),)), out_dims=(None, 0))(seeds)

    # x -> samples: (q, qd, qdd, d_stage, t) and their tangents along each seed (K, ...)
    state, dstate = vmap(lambda v: jvp(problem.sample_state, (x,), (v.expand_as(x),)),
                         out_dims=(None, 0))(seeds)
    q, qd, qdd = state[:3]
    if mode == "colours":
        body0, (dbody,) = problem.body_jvp(q, qd, qdd, dstate[:3])
    else:
        D = q.shape[-1]
        e = torch.eye(D, dtype=x.dtype, device=x.device)[:, None, None, :].expand(D, *q.shape)
        # (D, B, N, ...) per body quantity: its derivative by coordinate j at every sample,
        # for q, qd and qdd in turn (None where it is zero)
        body0, by = problem.body_jvp(q, qd, qdd, (e, None, None), (None, e, None),
                                     (None, None, e))
        dq = dstate[:3]                                           # 3 x (K, B, N, D)
        K = seeds.shape[0]

        def along(p0, *by_kind):
            out = torch.zeros(K, *p0.shape, dtype=x.dtype, device=x.device)
            flat_out = out.view(K, *p0.shape[:2], -1)
            for a, d in zip(by_kind, dq, strict=True):
                if a is None:
                    continue
                a = a.reshape(D, *p0.shape[:2], -1)
                for b in range(a.shape[1]):
                    flat_out[:, b] += torch.einsum("jnf,knj->knf", a[:, b].contiguous(),
                                                   d[:, b].contiguous())
            return out

        dbody = type(body0)(*(along(*z) for z in zip(body0, *by, strict=True)))

    def tail(q_, qd_, qdd_, d_, t_, body_):
        return outer(problem.assemble(q_, qd_, qdd_, d_, t_, body_))

    def jvp_one(dq_, dqd_, dqdd_, dd_, dt_, dbody_):
        return jvp(tail, (q, qd, qdd, state[3], state[4], body0),
                   (dq_, dqd_, dqdd_, dd_, dt_, dbody_))

    return vmap(jvp_one, out_dims=(None, 0))(*dstate, dbody)


__all__ = ["MODES", "compressed_jacobian"]
