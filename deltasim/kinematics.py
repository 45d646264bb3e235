"""Inverse and forward kinematics of the delta robot, its Jacobian and the Jacobian's derivative.

All functions work in the paper's base frame Σ (z along gravity, α positive downward) in SI
units, and accept batches: positions of shape (..., 3) give joint angles of shape (..., 3).

The chain constraint is eq. (1) with the sphere centres of eq. (10):
``|p - C_i(α_i)|² = L_b²``, ``C_i = ((Δr + L_a cos α_i) cos φ_i, (Δr + L_a cos α_i) sin φ_i,
L_a sin α_i)``. Differentiating it gives ``A(p, α) ṗ = B(p, α) α̇`` with rows
``A_i = (p - C_i)ᵀ`` and ``B = diag((p - C_i)·C_i'(α_i))``, hence the Jacobian
``J = B⁻¹A`` (α̇ = J ṗ).

References
----------
Angel & Viola (2018), Sections 2.2-2.3, eq. (1)-(5), (10).
"""

from __future__ import annotations

import math

import numpy as np

from deltasim.errors import WorkspaceError
from deltasim.geometry import BASE_QUAT_WORLD, PAPER_GEOMETRY, DeltaGeometry, base_to_world

DEFAULT_MAX_CONDITION = 50.0
"""Largest Jacobian condition number accepted as "not near a singularity". Over the authors'
trajectory cond(J) stays between 1.2 and 1.75; 50 keeps a wide margin while refusing poses where the
forearms are nearly coplanar or one chain is much nearer its singularity than the others."""
DEFAULT_MIN_CHAIN_MARGIN = 0.05
"""Smallest chain margin |(p − C_i)·C_i'(α_i)| / (L_a L_b) accepted (`chain_margins`). It is 0 when
a forearm lies in the plane of its arm and hinge axis (the arm stretched out straight or folded
onto its forearm: the motor cannot move the forearm's end along it, and row i of J grows as
1/margin). cond(J) cannot see this when the three chains approach it together, as on the z axis,
where the arms are straight at z = 809.34 mm with cond(J) = 7 but |J| in the thousands of rad/m.
0.05 keeps every forearm at least 2.9° out of that plane and |J| below about 72 rad/m over the
workspace (the authors' trajectories: margins >= 0.64, |J| <= 5 rad/m, cond(J) <= 1.75): the
analogue, per chain, of the bound of 50 on cond(J). Because the distance to the reach limit grows
with the square of that angle, the band refused is thin in millimetres: on the z axis points up to
z = 809.1 mm are accepted (0.23 mm short of the straight arms) and from 248.6 mm (0.7 mm below the
folded limit); at z = 500 mm x from -495.9 to 479.6 mm (0.3 mm inside the reach limits)."""


class DeltaKinematics:
    """Closed-form kinematics for one `DeltaGeometry` (positions in m, angles in rad)."""

    def __init__(self, geometry: DeltaGeometry, max_condition: float = DEFAULT_MAX_CONDITION,
                 min_chain_margin: float = DEFAULT_MIN_CHAIN_MARGIN):
        if not max_condition > 1.0:
            raise ValueError(f"max_condition must be > 1, got {max_condition!r}")
        if not 0.0 <= min_chain_margin < 1.0:
            raise ValueError(f"min_chain_margin must be in [0, 1), got {min_chain_margin!r}")
        self.geometry = geometry
        self.max_condition = float(max_condition)
        self.min_chain_margin = float(min_chain_margin)
        phi = geometry.chain_angles_rad
        self._cos_phi = np.cos(phi)
        self._sin_phi = np.sin(phi)
        self._dr = geometry.delta_r_m
        self._la = geometry.arm_length_m
        self._lb = geometry.forearm_length_m

    # -- sphere centres (eq. 10) ---------------------------------------------------------------
    def sphere_centres(self, alpha: np.ndarray) -> np.ndarray:
        """C_i(α_i) of eq. (10), shape (..., 3 chains, 3 coords): the elbow moved in by r."""
        alpha = np.asarray(alpha, dtype=float)
        rho = self._dr + self._la * np.cos(alpha)
        return np.stack([rho * self._cos_phi, rho * self._sin_phi, self._la * np.sin(alpha)], axis=-1)

    def sphere_centres_dalpha(self, alpha: np.ndarray) -> np.ndarray:
        """dC_i/dα_i, shape (..., 3, 3)."""
        alpha = np.asarray(alpha, dtype=float)
        s = -self._la * np.sin(alpha)
        return np.stack([s * self._cos_phi, s * self._sin_phi, self._la * np.cos(alpha)], axis=-1)

    def sphere_centres_d2alpha(self, alpha: np.ndarray) -> np.ndarray:
        """d²C_i/dα_i², shape (..., 3, 3)."""
        alpha = np.asarray(alpha, dtype=float)
        c = -self._la * np.cos(alpha)
        return np.stack([c * self._cos_phi, c * self._sin_phi, -self._la * np.sin(alpha)], axis=-1)

    # -- inverse kinematics (eq. 1-5) ----------------------------------------------------------
    def inverse(self, position_m: np.ndarray, check: bool = True) -> np.ndarray:
        """Joint angles α (rad) of platform position(s) p (m); the elbow-out branch of eq. (4)-(5).

        In chain i's frame (x' radial, y' tangential) the constraint reduces to
        ``X cos α + z sin α = K`` with ``X = x' - Δr``, ``K = (X² + y'² + z² + L_a² - L_b²)/(2 L_a)``,
        so ``α = atan2(z, X) - acos(K / hypot(X, z))``.

        Raises
        ------
        WorkspaceError
            If a chain cannot reach p, or (``check=True``) p is above the base plane or near a
            singularity (Jacobian condition number above ``max_condition``).
        """
        p = np.asarray(position_m, dtype=float)
        if p.shape[-1:] != (3,):
            raise ValueError(f"position must have shape (..., 3), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise WorkspaceError(f"position {format_mm(p)} is not finite")
        big_x, z, ratio = self._chain_plane(p)
        if np.any(np.abs(ratio) > 1.0):
            self._raise_unreachable(p, ratio)
        alpha = np.arctan2(z, big_x) - np.arccos(ratio)
        alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
        if check:
            self.check(p, alpha)
        return alpha

    def _chain_plane(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """X, z and K / hypot(X, z) of each chain (..., 3): the chain is reachable where |ratio| <= 1."""
        x, y, z = p[..., 0:1], p[..., 1:2], p[..., 2:3]
        xr = x * self._cos_phi + y * self._sin_phi
        yt = -x * self._sin_phi + y * self._cos_phi
        big_x = xr - self._dr
        k = (big_x**2 + yt**2 + z**2 + self._la**2 - self._lb**2) / (2.0 * self._la)
        with np.errstate(divide="ignore", invalid="ignore"):  # on a shoulder's axis (never inside the workspace)
            ratio = k / np.hypot(big_x, z)
        return big_x, z, ratio

    def _raise_unreachable(self, p: np.ndarray, ratio: np.ndarray) -> None:
        bad = np.argwhere(np.abs(ratio) > 1.0)[0]
        index, chain = tuple(bad[:-1]), int(bad[-1])
        point = p[index] if index else p
        why = (
            "too far from the shoulder: the forearm cannot stretch to it"
            if ratio[tuple(bad)] > 0 or np.linalg.norm(point) > self._lb
            else "too close to the shoulder: arm and forearm cannot fold onto it"
        )
        raise WorkspaceError(f"point {format_mm(point)} is outside the workspace: chain {chain + 1} cannot reach it ({why})")

    # -- forward kinematics (Section 2.3) --------------------------------------------------------
    def forward(self, alpha_rad: np.ndarray) -> np.ndarray:
        """Platform position (m) of joint angles α: intersection of the three spheres of radius L_b
        centred at C_i(α_i), on the branch below the shoulders (larger z, along gravity).

        Raises
        ------
        WorkspaceError
            If the spheres do not intersect (no assembly for these joint angles).
        """
        alpha = np.asarray(alpha_rad, dtype=float)
        c = self.sphere_centres(alpha)
        c1, c2, c3 = c[..., 0, :], c[..., 1, :], c[..., 2, :]
        # Trilateration in the frame (e_x, e_y, e_z) spanned by the centres.
        d21 = c2 - c1
        d = np.linalg.norm(d21, axis=-1, keepdims=True)
        ex = d21 / d
        d31 = c3 - c1
        i = np.sum(ex * d31, axis=-1, keepdims=True)
        ey_raw = d31 - i * ex
        jn = np.linalg.norm(ey_raw, axis=-1, keepdims=True)
        ey = ey_raw / jn
        ez = np.cross(ex, ey)
        # Equal radii: x = d/2, y = (i² + j² - 2 i x) / (2 j).
        px = d / 2.0
        py = (i**2 + jn**2 - 2.0 * i * px) / (2.0 * jn)
        pz2 = self._lb**2 - px**2 - py**2
        if np.any(pz2 < 0):
            raise WorkspaceError(f"joint angles {_fmt_deg(alpha)} have no assembly: the forearm spheres do not meet")
        pz = np.sqrt(pz2)
        base = c1 + px * ex + py * ey
        # Pick the branch along gravity (base-frame +z): the one the robot hangs in.
        sign = np.where(ez[..., 2:3] >= 0, 1.0, -1.0)
        return base + sign * pz * ez

    # -- Jacobian ------------------------------------------------------------------------------
    def _a_b(self, p: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.sphere_centres(alpha)
        dc = self.sphere_centres_dalpha(alpha)
        a = p[..., None, :] - c  # rows (p - C_i)
        b = np.sum(a * dc, axis=-1)  # diagonal entries
        return a, b, dc

    def jacobian(self, position_m: np.ndarray, alpha_rad: np.ndarray) -> np.ndarray:
        """J with α̇ = J ṗ (rad/m), shape (..., 3, 3)."""
        a, b, _ = self._a_b(np.asarray(position_m, float), np.asarray(alpha_rad, float))
        return a / b[..., :, None]

    def joint_velocity(self, position_m, alpha_rad, velocity_m_s) -> np.ndarray:
        """α̇ (rad/s) of a platform velocity ṗ (m/s)."""
        j = self.jacobian(position_m, alpha_rad)
        return np.einsum("...ij,...j->...i", j, np.asarray(velocity_m_s, float))

    def joint_acceleration(self, position_m, alpha_rad, velocity_m_s, alpha_dot_rad_s, acceleration_m_s2) -> np.ndarray:
        """α̈ (rad/s²) from the platform's p, ṗ, p̈: α̈ = J p̈ + J̇ ṗ."""
        j, jdot = self._jacobian_and_derivative(position_m, alpha_rad, velocity_m_s, alpha_dot_rad_s)
        pd = np.asarray(velocity_m_s, float)
        pdd = np.asarray(acceleration_m_s2, float)
        return np.einsum("...ij,...j->...i", j, pdd) + np.einsum("...ij,...j->...i", jdot, pd)

    def jacobian_dot(self, position_m, alpha_rad, velocity_m_s, alpha_dot_rad_s) -> np.ndarray:
        """dJ/dt (rad/(m·s)), shape (..., 3, 3), from J = B⁻¹A: J̇ = B⁻¹(Ȧ - Ḃ J)."""
        return self._jacobian_and_derivative(position_m, alpha_rad, velocity_m_s, alpha_dot_rad_s)[1]

    def _jacobian_and_derivative(self, position_m, alpha_rad, velocity_m_s, alpha_dot_rad_s):
        p = np.asarray(position_m, float)
        alpha = np.asarray(alpha_rad, float)
        pd = np.asarray(velocity_m_s, float)
        ad = np.asarray(alpha_dot_rad_s, float)
        a, b, dc = self._a_b(p, alpha)
        ddc = self.sphere_centres_d2alpha(alpha)
        a_dot = pd[..., None, :] - dc * ad[..., :, None]
        b_dot = np.sum(a_dot * dc, axis=-1) + np.sum(a * ddc, axis=-1) * ad
        j = a / b[..., :, None]
        return j, (a_dot - b_dot[..., :, None] * j) / b[..., :, None]

    def chain_margins(self, position_m, alpha_rad=None) -> np.ndarray:
        """|(p − C_i)·C_i'(α_i)| / (L_a L_b) per chain, shape (..., 3): the sine of the angle between
        forearm i and the plane of arm i and its hinge axis; 0 at chain i's (serial) singularity.

        This is |B_ii| scaled to [0, 1], so row i of J = B⁻¹A grows as 1/margin.
        """
        p = np.asarray(position_m, float)
        if alpha_rad is None:
            alpha_rad = self.inverse(p, check=False)
        _, b, _ = self._a_b(p, np.asarray(alpha_rad, float))
        return np.abs(b) / (self._la * self._lb)

    def rod_angles_rad(self, position_m, alpha_rad=None) -> np.ndarray:
        """Angle (rad) between each chain's rods and its arm's z axis, shape (..., 3): what the rod
        ball joints' cone (`DeltaGeometry.ball_cone_deg`) limits.

        The rods of chain i are parallel to p − C_i(α_i) (eq. 10), the arm's z axis is
        (−sin α_i cos φ_i, −sin α_i sin φ_i, cos α_i) in Σ.
        """
        p = np.asarray(position_m, float)
        alpha = self.inverse(p, check=False) if alpha_rad is None else np.asarray(alpha_rad, float)
        rod = p[..., None, :] - self.sphere_centres(alpha)
        s, c = np.sin(alpha), np.cos(alpha)
        along_z = -s * (rod[..., 0] * self._cos_phi + rod[..., 1] * self._sin_phi) + c * rod[..., 2]
        return np.arccos(np.clip(along_z / np.linalg.norm(rod, axis=-1), -1.0, 1.0))

    def stop_excess_deg(self, position_m, alpha_rad=None) -> np.ndarray:
        """How far (deg) poses (..., 3) are beyond each mechanical stop of the geometry, (..., 6): the
        shoulders 1-3 beyond `shoulder_range_deg`, then the rods of chains 1-3 beyond `ball_cone_deg`;
        <= 0 where a pose is within them."""
        p = np.asarray(position_m, float)
        alpha = self.inverse(p, check=False) if alpha_rad is None else np.asarray(alpha_rad, float)
        degrees = np.degrees(alpha)
        low, high = self.geometry.shoulder_range_deg
        cone = np.degrees(self.rod_angles_rad(p, alpha)) - self.geometry.ball_cone_deg
        return np.concatenate([np.maximum(low - degrees, degrees - high), cone], axis=-1)

    def condition_number(self, position_m, alpha_rad=None) -> np.ndarray:
        """2-norm condition number of J at p (computed from IK if α is not given)."""
        if alpha_rad is None:
            alpha_rad = self.inverse(position_m, check=False)
        return np.linalg.cond(self.jacobian(position_m, alpha_rad))

    # -- workspace checks ----------------------------------------------------------------------
    def regular(self, position_m: np.ndarray) -> np.ndarray:
        """Which positions (..., 3) `check` accepts, as a boolean array (...): reachable by every
        chain, below the base plane, every chain margin >= ``min_chain_margin`` and cond(J) <=
        ``max_condition``; never raises."""
        p = np.asarray(position_m, dtype=float)
        big_x, z, ratio = self._chain_plane(p)
        with np.errstate(divide="ignore", invalid="ignore"):
            reachable = np.all(np.abs(ratio) <= 1.0, axis=-1) & np.all(np.isfinite(p), axis=-1)
            alpha = np.where(reachable[..., None], np.arctan2(z, big_x) - np.arccos(np.clip(ratio, -1.0, 1.0)), 0.0)
            margin_ok = np.all(self.chain_margins(p, alpha) >= self.min_chain_margin, axis=-1)
            j = self.jacobian(p, alpha)
            j = np.where(np.isfinite(j), j, 0.0)
            cond = np.linalg.cond(j)
        return reachable & (p[..., 2] > 0.0) & margin_ok & (cond <= self.max_condition)

    def check(self, position_m: np.ndarray, alpha_rad: np.ndarray) -> None:
        """Refuse poses above the base plane or near a singularity: a chain margin below
        `min_chain_margin` (an arm stretched out or folded), or cond(J) > `max_condition`."""
        p = np.asarray(position_m, float)
        if np.any(p[..., 2] <= 0.0):
            index = np.argwhere(p[..., 2] <= 0.0)[0]
            point = p[tuple(index)] if p.ndim > 1 else p
            raise WorkspaceError(f"point {format_mm(point)} is outside the workspace: it is not below the base plane (z must be > 0, along gravity)")
        margins = self.chain_margins(p, alpha_rad).reshape(-1, 3)
        low = ~(np.min(margins, axis=1) >= self.min_chain_margin)
        if np.any(low):
            k = int(np.argmax(low))
            chain = int(np.argmin(np.where(np.isfinite(margins[k]), margins[k], -1.0)))
            point = p.reshape(-1, 3)[k]
            angle = math.degrees(math.asin(min(1.0, float(margins[k, chain]))))
            raise WorkspaceError(
                f"point {format_mm(point)} is too close to a singularity: chain {chain + 1}'s arm is nearly stretched out "
                f"or folded (its forearm is {angle:.1f}° out of the plane of its arm and hinge, chain margin "
                f"{margins[k, chain]:.3g}; at least {self.min_chain_margin:g}, i.e. "
                f"{math.degrees(math.asin(self.min_chain_margin)):.1f}°, is needed)"
            )
        cond = np.atleast_1d(self.condition_number(p, alpha_rad))
        if np.any(~(cond <= self.max_condition)):
            k = int(np.argmax(np.where(np.isfinite(cond), cond, np.inf)))
            point = p.reshape(-1, 3)[k]
            raise WorkspaceError(
                f"point {format_mm(point)} is too close to a singularity: Jacobian condition number "
                f"{cond.reshape(-1)[k]:.3g} exceeds {self.max_condition:g}"
            )


def format_mm(p: np.ndarray) -> str:
    """A position (m) as the "(x, y, z) mm" every workspace message uses."""
    p = np.asarray(p, float).reshape(-1)[:3] * 1e3
    return "(" + ", ".join(f"{v:.1f}" for v in p) + ") mm"


def _fmt_deg(a: np.ndarray) -> str:
    a = np.degrees(np.asarray(a, float).reshape(-1)[:3])
    return "(" + ", ".join(f"{v:.2f}" for v in a) + ") deg"


def home_position_m(geometry: DeltaGeometry = PAPER_GEOMETRY) -> np.ndarray:
    """The robot's home pose in Σ (m); the authors' planner's is (0, 0, 360) mm."""
    return np.array(geometry.home_position_m, dtype=float)


# -- the whole mechanism's configuration (MuJoCo's qpos) ---------------------------------------
def arm_rotation(g: DeltaGeometry, chain: int, alpha: float) -> np.ndarray:
    """Rotation (Σ ← arm body) of arm `chain` at angle α: x radial-out tilted down by α, y along the hinge."""
    u, t = g.radial_unit(chain), g.tangent_unit(chain)
    z = np.cross(u, t)
    x_arm = math.cos(alpha) * u + math.sin(alpha) * z
    z_arm = -math.sin(alpha) * u + math.cos(alpha) * z
    return np.column_stack([x_arm, t, z_arm])


def _quats_from_z(direction: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z), (N, 4), of the smallest rotations taking +z onto each direction (N, 3)."""
    d = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    w = 1.0 + d[:, 2]
    q = np.stack([w, -d[:, 1], d[:, 0], np.zeros_like(w)], axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q[w < 1e-12] = (0.0, 1.0, 0.0, 0.0)  # opposite: rotate π about x
    return q


def _quat_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of unit quaternions (w, x, y, z), (N, 4)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def _quat_from_z(direction: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of the smallest rotation taking +z onto `direction`."""
    d = direction / np.linalg.norm(direction)
    w = 1.0 + d[2]
    if w < 1e-12:  # opposite: rotate π about x
        return np.array([0.0, 1.0, 0.0, 0.0])
    q = np.array([w, -d[1], d[0], 0.0])
    return q / np.linalg.norm(q)


def closed_chain_qpos(g: DeltaGeometry, position_m: np.ndarray, kinematics: DeltaKinematics | None = None) -> np.ndarray:
    """Every joint of the mechanism with all six loops closed exactly at platform position p (Σ, m).

    In the generated model's qpos order: for each chain i, the shoulder angle α_i and the two rod
    ball joints' quaternions (parallel rods, so equal), then the platform's free joint (MuJoCo
    world position and Σ's orientation, since the platform only translates). One pose, in the
    operations the FMU's C plant repeats bit for bit (`closed_chain_states` is the same for many
    poses, vectorised, equal to rounding).
    """
    kin = kinematics or DeltaKinematics(g)
    p = np.asarray(position_m, float)
    alpha = kin.inverse(p, check=False)
    qpos: list[np.ndarray] = []
    for i in range(3):
        rot = arm_rotation(g, i, alpha[i])
        u = g.radial_unit(i)
        rod_dir_base = p + g.platform_radius_m * u - (g.base_radius_m * u + g.arm_length_m * rot[:, 0])
        q_rod = _quat_from_z(rot.T @ rod_dir_base)
        qpos += [alpha[i : i + 1], q_rod, q_rod]  # shoulder, rod a, rod b
    qpos += [base_to_world(g, p), np.array(BASE_QUAT_WORLD)]
    return np.concatenate(qpos)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis (numpy's `cross` costs more in its axis handling than in the products here)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def closed_chain_states(g: DeltaGeometry, position_m: np.ndarray, velocity_m_s: np.ndarray | None = None,
                        acceleration_m_s2: np.ndarray | None = None, kinematics: DeltaKinematics | None = None
                        ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """MuJoCo's qpos (N, nq), qvel (N, nv) and qacc (N, nv) of the whole mechanism moving with the
    platform's p, ṗ, p̈ (Σ, (N, 3) each), every loop closed exactly; qvel (qacc) None without ṗ (p̈).
    ṗ and p̈ may also be (N, V, 3), V motions through each configuration: then qvel and qacc are (N, V, nv)
    (the configuration's part is computed once).

    Chain i: the shoulder α_i, α̇_i = J ṗ, α̈_i = J p̈ + J̇ ṗ. Its rods are parallel to
    w = p − C_i(α_i) (eq. 10), of length L_b, with ẇ = ṗ − C_i' α̇_i and ẅ = p̈ − C_i'' α̇_i² − C_i' α̈_i;
    each turns with ω_r = d × ḋ (d = w / L_b: no spin about its own axis, which the loops leave
    free and only its ~4·10⁻⁷ kg·m² spin inertia feels), the arm with ω_a = −α̇_i t_i (its hinge is
    the arm's −y). A ball joint's qvel is the rod's angular velocity relative to the arm in the
    rod's frame, R_rᵀ(ω_r − ω_a), its qacc the time derivative of that, R_rᵀ(ω̇_r − ω̇_a + ω_r × ω_a).
    The platform's free joint: MuJoCo world position and Σ's orientation; world linear velocity and
    acceleration, no rotation.
    """
    kin = kinematics or DeltaKinematics(g)
    p = np.asarray(position_m, float).reshape(-1, 3)
    n = len(p)
    alpha = kin.inverse(p, check=False)
    moving = velocity_m_s is not None
    accelerating = moving and acceleration_m_s2 is not None
    several = velocity_m_s is not None and np.ndim(velocity_m_s) == 3
    if moving:
        v = np.asarray(velocity_m_s, float).reshape(n, -1, 3)  # (N, V, 3)
        p1, alpha1 = p[:, None, :], alpha[:, None, :]
        alpha_dot = kin.joint_velocity(p1, alpha1, v)
    if accelerating:
        a = np.broadcast_to(np.asarray(acceleration_m_s2, float).reshape(n, -1, 3), v.shape)
        alpha_ddot = kin.joint_acceleration(p1, alpha1, v, alpha_dot, a)
    centres = kin.sphere_centres(alpha)
    qpos, qvel, qacc = [], [], []
    la = g.arm_length_m
    for i in range(3):
        u, t = g.radial_unit(i), g.tangent_unit(i)
        z = np.cross(u, t)
        c, s = np.cos(alpha[:, i])[:, None], np.sin(alpha[:, i])[:, None]
        x_arm, z_arm = c * u + s * z, -s * u + c * z
        arm = np.stack([x_arm, np.broadcast_to(t, x_arm.shape), z_arm], axis=-1)  # Σ ← arm, (N, 3, 3)
        w = p - centres[:, i, :]
        q_rod = _quats_from_z(np.einsum("nji,nj->ni", arm, w))
        qpos += [alpha[:, i:i + 1], q_rod, q_rod]  # shoulder, rod a, rod b
        if not moving:
            continue
        rod = arm @ _quat_matrices(q_rod)  # Σ ← rod
        length = np.linalg.norm(w, axis=-1, keepdims=True)[:, None, :]
        d = (w[:, None, :] / length)  # (N, 1, 3)
        ad = alpha_dot[..., i:i + 1]  # (N, V, 1)
        w_dot = v - la * z_arm[:, None, :] * ad
        omega_rod = _cross(d, w_dot / length)
        omega_arm = -ad * t
        ball_vel = np.einsum("nji,nvj->nvi", rod, omega_rod - omega_arm)
        qvel += [ad, ball_vel, ball_vel]
        if not accelerating:
            continue
        add = alpha_ddot[..., i:i + 1]
        w_ddot = a + la * x_arm[:, None, :] * ad**2 - la * z_arm[:, None, :] * add
        omega_rod_dot = _cross(d, w_ddot / length)
        ball_acc = np.einsum("nji,nvj->nvi", rod, omega_rod_dot + add * t + _cross(omega_rod, omega_arm))
        qacc += [add, ball_acc, ball_acc]
    qpos += [base_to_world(g, p), np.broadcast_to(np.array(BASE_QUAT_WORLD), (n, 4))]
    to_world = np.array([1.0, -1.0, -1.0])  # Σ is π about world x: velocities map as (x, −y, −z)
    if moving:
        zeros = np.zeros(v.shape)
        qvel += [v * to_world, zeros]
    if accelerating:
        qacc += [a * to_world, zeros]
    out_vel = np.concatenate(qvel, axis=-1) if moving else None
    out_acc = np.concatenate(qacc, axis=-1) if accelerating else None
    if moving and not several:  # (N, 1, nv) -> (N, nv)
        out_vel = out_vel[:, 0]  # type: ignore[index]
        out_acc = out_acc[:, 0] if out_acc is not None else None
    return np.concatenate(qpos, axis=1), out_vel, out_acc
