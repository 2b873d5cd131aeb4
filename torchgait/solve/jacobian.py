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
- "colours": the samples' tangents by the written-out forward mode (`sample_tangents`),
  the constraints' by functorch's forward mode along the K seeds, the body by the
  written-out forward mode (`GaitProblem.body_jvp`: kinematics_jvp and igf_wrench_jvp,
  plain tensor operations with the K tangents as a leading dimension).
- "pointwise" (the default): as "colours", but the body's derivatives are taken by each of
  the D coordinates q_j, qd_j, qdd_j set at every sample at once (3 D tangents, whatever
  K), which is exact because the body quantities at a sample depend on the coordinates at
  that sample only. Those derivatives come in closed form from the DOFs' geometric
  Jacobian columns and their time derivatives (GaitProblem.body_partials,
  model/kinematics.py kinematics_partials), not from the recursion. The seeds' tangents
  of the body are then contracted from these, one variant at a time (BLAS picks kernels by
  the operands' shapes, and a variant's Jacobian must not depend on its batch).

On the level walk (B = 1, 134 colours, 2 cores) the three took about 280 / 170 / 125 ms
with the pointwise body derivatives from the recursion; in closed form the pointwise one
takes 91 ms (fastest of 30 calls; 166 ms before, measured side by side). With the zero
tangents' plain Meta kernels (`fast_zero_tangents`) and the samples' tangents written out,
an LM Jacobian in the level walk's solve takes 47 ms on average against 69 ms before
(scripts/profile_solve.py, two runs of each alternating; docs/benchmark_notes.md).
"""

from __future__ import annotations

import contextlib

import torch

from .. import spline

MODES = ("pointwise", "colours", "direct")

# ------------------------------------------------------------ the zero tangents' shapes
# In forward mode, a binary op between a tensor that has a tangent and one that has none
# (x * c, x + 1.0; nearly every constant of the model and the constraints) gives the
# constant an efficient zero tangent (a ZeroTensor), and ATen's ZeroTensor kernels of add,
# sub, mul, div (and the boxed fallback, linalg_cross's) find their result's shape and
# dtype by running the op on the Meta device. torch registers its Python references
# (torch._refs) as those Meta kernels: about 0.2 ms a call, and the first call imports
# torch._dynamo (about a second). One Jacobian of the paper's walk makes 56 such calls,
# 14 ms of its 81 ms (measured side by side, torch 2.13 on 2 cores). While a Jacobian is
# formed, `binary_meta` stands in for them: the broadcast shape and torch.result_type,
# which is what those references give for these ops (tests/solve/test_jacobian.py compares
# the two). The override is scoped (torch.library's scoped registration, undone on exit;
# nested scopes stack, and another thread's meta computations inside the scope see the
# plain kernel too) and can be turned off with FAST_ZERO_TANGENTS = False.
FAST_ZERO_TANGENTS = True
_BINARY_OPS = ("add.Tensor", "sub.Tensor", "mul.Tensor", "div.Tensor", "linalg_cross")


def binary_meta(a, b, *, true_division: bool = False) -> torch.Tensor:
    """The Meta result of add / sub / mul / div (.Tensor overloads) and linalg_cross of a
    and b (tensors, or Python numbers, as which the dispatcher hands a wrapped number to a
    Python kernel): an empty meta tensor of their broadcast shape and promoted dtype
    (floating for true_division)."""
    dtype = torch.result_type(a, b)
    if true_division and not (dtype.is_floating_point or dtype.is_complex):
        dtype = torch.get_default_dtype()
    tensors = [t for t in (a, b) if isinstance(t, torch.Tensor)]
    if len(tensors) == 2 and tensors[0].shape != tensors[1].shape:
        # broadcast_tensors expands in C++; torch.broadcast_shapes is Python (torch._refs)
        tensors = torch.broadcast_tensors(*tensors)
    return torch.empty(tensors[0].shape, dtype=dtype, device="meta")


def _arith_meta(a, b, *args, **kwargs):      # add and sub take alpha, linalg_cross dim
    return binary_meta(a, b)


def _div_meta(a, b):
    return binary_meta(a, b, true_division=True)


@contextlib.contextmanager
def fast_zero_tangents():
    """Within the block, the Meta kernels of `_BINARY_OPS` are `binary_meta` (see above);
    a no-op where FAST_ZERO_TANGENTS is False or torch has no scoped registration."""
    scoped = getattr(torch.library, "_scoped_library", None)
    if not FAST_ZERO_TANGENTS or scoped is None:
        yield
        return
    with scoped("aten", "IMPL") as lib:
        for op in _BINARY_OPS:
            lib.impl(op, _div_meta if op.startswith("div") else _arith_meta, "Meta")
        yield


def sample_tangents(problem, x: torch.Tensor, seeds: torch.Tensor):
    """problem.sample_state(x) and its tangents along the seeds (K, n): (state, dstate),
    state = (q, qd, qdd (B, N, D), d_stage (B, G), t (B, N)) and dstate the same with a
    leading K, as functorch's vmapped jvp gives them, by the written-out forward mode.

    x's control-point part enters the samples linearly: at fixed knots, q = S c with S
    (B, N, n_ctrl) the basis functions' matrix (4 per row) and c the control points (mapped
    from x as `GaitProblem.control_points` does), so a seed's share is S times its control
    points, one batched product for every seed. The knot-gap part (softplus) moves the knots
    (linear in the gaps), the sample times (linear in the knots) and so the basis functions
    (`spline._basis_terms`); it is formed along the G + 4 gap columns' unit vectors and each
    seed combines them. On the level walk (134 colours) 5 ms against 13 ms for functorch's
    vmapped jvp, whose 0.1 ms or so per operator made it overhead-bound.
    """
    B, n = x.shape
    nc, G = problem.D * problem.n_free, problem.G
    ctrl, d_stage, knots, t = problem.sample_splines(x)
    seg = problem.sample_segment                                         # (N,)
    state = (*spline.evaluate(ctrl, knots, t, seg), d_stage, t)          # sample_state(x)
    near = (seg[:, None] + torch.arange(4, device=seg.device)).expand(B, -1, -1)  # (B, N, 4)
    # the gap columns' unit tangents (U = G + 4): d = d_min + softplus(z), dd = sigmoid(z)
    unit = torch.eye(n - nc, dtype=x.dtype, device=x.device)[:, None]   # (U, 1, U)
    dz = torch.sigmoid(x[:, nc:]) * unit                                 # (U, B, U)
    dknots = spline._relative_knots(problem.knot_gaps(dz[..., :G], dz[..., G:]))
    dt = spline._sample_times(dknots, problem.settings.samples_per_segment, include_end=True)
    basis, dbasis = spline._basis_terms(knots, seg.expand(B, -1), t, dknots, dt)
    ctrl_t = problem.control_points(seeds[:, None, :])                   # (K, B|1, D, n_ctrl)
    K, D, N = ctrl_t.shape[0], ctrl_t.shape[2], near.shape[1]
    ctrl_t = ctrl_t.expand(K, B, D, -1)
    sg = seeds[:, nc:]                                                   # (K, U)
    out = [x.new_empty(K, B, N, D) for _ in range(3)]
    dd_stage, dt_k = x.new_empty(K, B, G), x.new_empty(K, B, N)
    # the products one variant at a time: BLAS picks kernels by the operands' shapes, and a
    # variant's tangents must not depend on its batch
    for b in range(B):
        # (n_ctrl, K D), contiguous whatever B (a view of other strides at B = 1 would get
        # another kernel)
        cols = ctrl_t[:, b].permute(2, 0, 1).contiguous().view(-1, K * D)
        for i, (m, dm) in enumerate(zip(basis, dbasis, strict=True)):
            S = x.new_zeros(N, ctrl.shape[-1]).scatter_(-1, near[b], m[b])  # (N, n_ctrl)
            dS = x.new_zeros(dm.shape[0], N, ctrl.shape[-1]).scatter_(
                -1, near[b].expand(dm.shape[0], -1, -1), dm[:, b])       # (U, N, n_ctrl)
            gap = (dS @ ctrl[b].t()).flatten(1)                          # (U, N D)
            out[i][:, b] = ((S @ cols).view(N, K, D).transpose(0, 1)
                            + (sg @ gap).view(K, N, D))
        dd_stage[:, b] = sg @ dz[:, b, :G]
        dt_k[:, b] = sg @ dt[:, b]
    return state, (*out, dd_stage, dt_k)


def _own_storage(t: torch.Tensor | None) -> torch.Tensor | None:
    """t itself where it is contiguous and holds its whole storage, else a contiguous copy
    (the same values in storage of its own); None stays None."""
    if t is None:
        return None
    whole = t.storage_offset() == 0 and \
        t.untyped_storage().nbytes() == t.numel() * t.element_size()
    return t if whole and t.is_contiguous() else t.clone(memory_format=torch.contiguous_format)


def compressed_jacobian(problem, x: torch.Tensor, seeds: torch.Tensor, outer,
                        mode: str = "pointwise", primal: tuple | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """F = outer(problem.evaluate(x)) and its directional derivatives along the seeds.

    Args:
        problem: a GaitProblem with B variants.
        x: (B, n) design vectors.
        seeds: (K, n) directions, the same for every variant.
        outer: Evaluation -> (B, M) tensor, or a tuple of (B, M_i) tensors; pure (no
            data-dependent control flow on values that carry a tangent).
        mode: one of MODES (module docstring).
        primal: (BodyPieces, Kinematics) of problem.evaluate(x) (its `body` and `kin`), when
            the caller has them: "pointwise" then takes the body there instead of computing
            it again (the other modes ignore it).
    Returns:
        F (B, M) and Jc (K, B, M), Jc[k, b] = dF_b/dx_b . seeds[k]; for a tuple-valued
        outer, the tuples of its blocks' (B, M_i) and (K, B, M_i).
    """
    if mode not in MODES:
        raise ValueError(f"mode = {mode!r}: allowed {', '.join(map(repr, MODES))}")
    with fast_zero_tangents():
        return _compressed_jacobian(problem, x, seeds, outer, mode, primal)


def _compressed_jacobian(problem, x, seeds, outer, mode, primal=None):
    jvp, vmap = torch.func.jvp, torch.func.vmap
    if mode == "direct":
        fun = lambda z: outer(problem.evaluate(z))  # noqa: E731
        return vmap(lambda t: jvp(fun, (x,), (t.expand_as(x),)), out_dims=(None, 0))(seeds)

    # x -> samples: (q, qd, qdd, d_stage, t) and their tangents along each seed (K, ...)
    state, dstate = sample_tangents(problem, x, seeds)
    q, qd, qdd = state[:3]
    if mode == "colours":
        body0, (dbody,) = problem.body_jvp(q, qd, qdd, dstate[:3])
    else:
        D = q.shape[-1]
        # (D, B, N, ...) per body quantity: its derivative by coordinate j at every sample,
        # for q, qd and qdd in turn (None where it is zero), in closed form
        body0, by = problem.body_partials(q, qd, qdd, primal)
        dq = dstate[:3]                                           # 3 x (K, B, N, D)
        K = seeds.shape[0]

        # one contraction per variant for every field and kind at once:
        # A (3D, B, N, F) stacks the derivatives by q_j, qd_j, qdd_j (rows) of every field's
        # flattened components (columns, zeros where a field does not depend on a kind),
        # and the seeds' tangents dq (K, B, N, 3D) likewise
        B, N = q.shape[:2]
        widths = [p0[0, 0].numel() for p0 in body0]
        F_all = sum(widths)
        blocks = []
        for kind in by:
            cols = [torch.zeros(D, B, N, w, dtype=x.dtype, device=x.device) if a is None
                    else a.reshape(D, B, N, w) for a, w in zip(kind, widths, strict=True)]
            blocks.append(torch.cat(cols, -1))
        A = torch.cat(blocks, 0)                                  # (3D, B, N, F)
        dall = torch.cat(dq, -1)                                  # (K, B, N, 3D)
        flat = torch.empty(K, B, N, F_all, dtype=x.dtype, device=x.device)
        for b in range(B):
            flat[:, b] = torch.einsum("jnf,knj->knf", A[:, b].contiguous(),
                                      dall[:, b].contiguous())
        parts = flat.split(widths, -1)
        dbody = type(body0)(*(t.contiguous().view(K, *p0.shape)
                              for t, p0 in zip(parts, body0, strict=True)))

    # primals with storage of their own: functorch's jvp gives a primal that views a larger
    # storage (the trunk line's ends are views of the frames' origins, (B, N, 31, 3)) a
    # zero tangent the size of that whole storage for every seed, and copies the tangent
    # in (`_new_zeros_with_same_feature_meta`): 2 x 4.3 MB filled and copied per Jacobian
    # on the paper's walk. The values are the same.
    body0 = type(body0)(*(_own_storage(p) for p in body0))
    q, qd, qdd = (_own_storage(t) for t in (q, qd, qdd))

    def tail(q_, qd_, qdd_, d_, t_, body_):
        return outer(problem.assemble(q_, qd_, qdd_, d_, t_, body_))

    def jvp_one(dq_, dqd_, dqdd_, dd_, dt_, dbody_):
        return jvp(tail, (q, qd, qdd, state[3], state[4], body0),
                   (dq_, dqd_, dqdd_, dd_, dt_, dbody_))

    return vmap(jvp_one, out_dims=(None, 0))(*dstate, dbody)


__all__ = ["MODES", "compressed_jacobian", "fast_zero_tangents", "sample_tangents"]
