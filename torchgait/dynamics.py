"""Inertial-and-gravity resultant, ZMP, yaw moment and friction (Kim et al. 2008, Eqs. 1-8, 33-36, 42).

Point masses at segment COMs; segment angular momentum neglected (H_G^i = 0, Sec. 2.1.1).
Everything is in the ground frame (x anterior along the surface, y left, z the
surface normal n); a slope enters only through the gravity vector (Eq. 42).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

STANDARD_GRAVITY = 9.81  # m/s^2, as in the paper


def slope_gravity(slope, g0: float = STANDARD_GRAVITY, *, slope_unit: str = "rise_over_run",
                  dtype=torch.float64, device=None) -> torch.Tensor:
    """Gravity in the ground frame of an incline (Eq. 42): g = -g0 (sin a e_x + cos a e_z).

    Args:
        slope: (B,) or scalar incline; positive is uphill in +x.
        slope_unit: "rise_over_run" (a = atan(slope), the default: a road-grade
            reading of the paper's "slope 0.15" = 8.53 deg) or "radians".
    Returns:
        (B, 3) gravity vector [m/s^2].
    """
    s = torch.as_tensor(slope, dtype=dtype, device=device).reshape(-1)
    if slope_unit == "rise_over_run":
        a = torch.atan(s)
    elif slope_unit == "radians":
        a = s
    else:
        raise ValueError(f"slope_unit = {slope_unit!r}: allowed 'rise_over_run' or 'radians'")
    return -g0 * torch.stack([torch.sin(a), torch.zeros_like(a), torch.cos(a)], -1)


@dataclass(frozen=True)
class Wrench:
    """Resultant of inertial and gravity forces (IGF) over the body, ground frame.

    force: (B, T, 3) R^IGF = sum_i m_i (g - a_i) [N] (Eq. 7).
    moment_O: (B, T, 3) its moment about the ground origin [N m] (Eq. 8).
    zmp: (B, T, 3) zero-moment point on the surface z = 0 [m] (Eq. 6).
    yaw: (B, T) yaw moment about the ZMP, M_D . n [N m] (Eq. 34).
    normal: (B, T) ground reaction normal force -R.n [N] (> 0 when the ground pushes).
    tangential: (B, T) ground reaction in-plane magnitude |R x n| [N] (Eq. 36).
    """

    force: torch.Tensor
    moment_O: torch.Tensor
    zmp: torch.Tensor
    yaw: torch.Tensor
    normal: torch.Tensor
    tangential: torch.Tensor


def igf_wrench(mass: torch.Tensor, com_pos: torch.Tensor, com_acc: torch.Tensor,
               gravity: torch.Tensor, eps: float = 1e-9) -> Wrench:
    """ZMP and friction quantities from segment point masses.

    Args:
        mass: (B|1, S) segment masses [kg].
        com_pos, com_acc: (B, T, S, 3) segment COM positions [m] and accelerations [m/s^2].
        gravity: (B|1, 3) gravity [m/s^2], ground frame.
    Returns:
        Wrench, shapes on the class.
    """
    m = mass[:, None, :, None]                          # (B, 1, S, 1)
    f_i = m * (gravity[:, None, None, :] - com_acc)     # (B, T, S, 3)
    R = f_i.sum(2)
    M_O = torch.linalg.cross(com_pos, f_i, dim=-1).sum(2)
    # Eq. 6 with n = e_z: x_D = (n x M_O) / (n . R)
    Rz = R[..., 2]
    # Rz is -body weight (about -800 N) in any sensible motion; the guard only keeps
    # the gradient finite if an iterate produces a free fall.
    Rz_safe = torch.where(Rz.abs() > eps, Rz, torch.full_like(Rz, -eps))
    zmp = torch.stack([-M_O[..., 1] / Rz_safe, M_O[..., 0] / Rz_safe, torch.zeros_like(Rz)], -1)
    # Eq. 4: M_D = M_O - x_D x R; yaw = M_D . n
    yaw = M_O[..., 2] - (zmp[..., 0] * R[..., 1] - zmp[..., 1] * R[..., 0])
    tangential = torch.sqrt(R[..., 0] ** 2 + R[..., 1] ** 2 + eps ** 2) - eps
    return Wrench(R, M_O, zmp, yaw, -Rz, tangential)


def igf_wrench_jvp(mass: torch.Tensor, com_pos: torch.Tensor, com_acc: torch.Tensor,
                   gravity: torch.Tensor, d_pos: torch.Tensor, d_acc: torch.Tensor,
                   eps: float = 1e-9) -> Wrench:
    """Directional derivatives of `igf_wrench` along K tangents at once, by the product and
    quotient rules (equal to forward-mode autograd to rounding, tests/test_dynamics.py).

    Args: as `igf_wrench`, and d_pos, d_acc: (K, B, T, S, 3) tangents of com_pos, com_acc
        (d_pos None: zero).
    Returns: Wrench whose fields are the tangents, each (K, *shape of the primal field).
    """
    m = mass[:, None, :, None]
    f_i = m * (gravity[:, None, None, :] - com_acc)
    R = f_i.sum(2)
    M_O = torch.linalg.cross(com_pos, f_i, dim=-1).sum(2)
    Rz = R[..., 2]
    big = Rz.abs() > eps
    Rz_safe = torch.where(big, Rz, torch.full_like(Rz, -eps))
    zx, zy = -M_O[..., 1] / Rz_safe, M_O[..., 0] / Rz_safe
    t_f = -m * d_acc
    t_R = t_f.sum(3)
    t_M = torch.linalg.cross(com_pos.expand_as(t_f), t_f, dim=-1)
    if d_pos is not None:
        t_M = t_M + torch.linalg.cross(d_pos, f_i.expand_as(d_pos), dim=-1)
    t_M = t_M.sum(3)
    t_Rz = torch.where(big, t_R[..., 2], torch.zeros_like(t_R[..., 2]))
    t_zx = -t_M[..., 1] / Rz_safe - zx * t_Rz / Rz_safe
    t_zy = t_M[..., 0] / Rz_safe - zy * t_Rz / Rz_safe
    t_zmp = torch.stack([t_zx, t_zy, torch.zeros_like(t_zx)], -1)
    t_yaw = t_M[..., 2] - (t_zx * R[..., 1] + zx * t_R[..., 1] - t_zy * R[..., 0] - zy * t_R[..., 0])
    rt = torch.sqrt(R[..., 0] ** 2 + R[..., 1] ** 2 + eps ** 2)
    t_tan = (R[..., 0] * t_R[..., 0] + R[..., 1] * t_R[..., 1]) / rt
    return Wrench(t_R, t_M, t_zmp, t_yaw, -t_R[..., 2], t_tan)


def unit(v: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """v / |v| over the last dim, (..., 3) -> (..., 3)."""
    return v / torch.sqrt((v * v).sum(-1, keepdim=True) + eps)


def trunk_tilt(pelvis: torch.Tensor, sp3: torch.Tensor, gravity: torch.Tensor):
    """Upright-trunk measure (Eq. 27) with a unit gravity direction, and the tilt angle.

    Args:
        pelvis, sp3: (B, T, 3) pelvis centre and third spinal joint centre [m].
        gravity: (B|1, 3) gravity [m/s^2].
    Returns:
        f_utp: (B, T) |(x_pelv - x_sp3) x g_hat|^2 [m^2].
        tilt: (B, T) angle between the spine segment and the vertical -g [rad].
    """
    g_hat = unit(gravity)[:, None, :]
    d = pelvis - sp3
    c = torch.linalg.cross(d, g_hat.expand_as(d), dim=-1)
    f = (c * c).sum(-1)
    # the spine segment sp3 - pelvis = -d points along -g_hat when upright
    norm = torch.sqrt((d * d).sum(-1) + 1e-30)
    tilt = torch.atan2(torch.sqrt(f + 1e-30), (d * g_hat).sum(-1) / norm * norm)
    return f, tilt
