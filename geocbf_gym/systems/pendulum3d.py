"""3D rigid-body pendulum on SO(3) (SPEC.md §4).

State ``R ∈ SO(3)`` and body angular velocity ``Ω``; input torque ``τ``:
Ṙ = R hat(Ω), J Ω̇ = JΩ × Ω + τ, with J = diag(0.1, 0.2, 0.5).  For a moving rotation R_c(t)
with body rate Ω_c and Ω̇_c, and R̃ = R_cᵀ R:

* Ψ = ½ tr(I − R̃), e_q = e_R = ½ vee(R̃ − R̃ᵀ),
* transport: e_v = e_Ω = Ω − R̃ᵀ Ω_c,
* ė_R = C e_Ω with C = ½(tr(R̃) I − R̃ᵀ),
* ė_Ω = J⁻¹τ + J⁻¹(JΩ × Ω) + Ω × R̃ᵀΩ_c − R̃ᵀΩ̇_c, so B = J⁻¹ and
  τ_ff = Ω × JΩ + J(−Ω × R̃ᵀΩ_c + R̃ᵀΩ̇_c).
"""

from __future__ import annotations

import numpy as np

from geocbf_gym.geometry import so3
from geocbf_gym.geometry.so3 import cross
from geocbf_gym.systems.base import ErrorKinematics, ManifoldSystem, sqrt
from geocbf_gym.systems.curves import PointSample

__all__ = ["RigidBodyPendulum"]

# Newton–Schulz projection: below this drift one step reaches rounding level (¾ε² < 1e-16).
_ONE_STEP_DRIFT = 1e-8
_MAX_PROJECTION_STEPS = 4


class RigidBodyPendulum(ManifoldSystem):
    manifold = "SO3"
    configuration_shape = (3, 3)

    def __init__(self, inertia=(0.1, 0.2, 0.5)) -> None:
        inertia = np.array(inertia, dtype=float)
        if inertia.shape != (3,) or not np.all(np.isfinite(inertia)) or np.any(inertia <= 0):
            raise ValueError(f"inertia must be 3 positive principal moments, got {inertia}")
        self.inertia = inertia
        self._inverse_inertia = 1.0 / inertia
        self._metric = np.diag(inertia)
        self._inertia_flat = tuple(inertia.tolist())

    def dynamics(self, q, v, u):
        omega = v
        # R hat(Ω) column by column: R hat(Ω) = [R (Ω × e_k)]_k, written as products with R's columns.
        w0, w1, w2 = omega[..., 0, None], omega[..., 1, None], omega[..., 2, None]
        r0, r1, r2 = q[..., :, 0], q[..., :, 1], q[..., :, 2]
        q_dot = np.stack((w2 * r1 - w1 * r2, w0 * r2 - w2 * r0, w1 * r0 - w0 * r1), axis=-1)
        # derivative_flat's order: (JΩ × Ω + τ) / J, a division, not a product with J⁻¹.
        omega_dot = (cross(self.inertia * omega, omega) + u) / self.inertia
        return q_dot, omega_dot

    def project(self, q, v):
        return self.rows_to_state(self.project_flat(self.state_rows(q, v)))

    def derivative_flat(self, x, u):
        r00, r01, r02, r10, r11, r12, r20, r21, r22, w0, w1, w2 = x
        J0, J1, J2 = self._inertia_flat
        j0, j1, j2 = J0 * w0, J1 * w1, J2 * w2
        return (
            r01 * w2 - r02 * w1,
            r02 * w0 - r00 * w2,
            r00 * w1 - r01 * w0,
            r11 * w2 - r12 * w1,
            r12 * w0 - r10 * w2,
            r10 * w1 - r11 * w0,
            r21 * w2 - r22 * w1,
            r22 * w0 - r20 * w2,
            r20 * w1 - r21 * w0,
            (j1 * w2 - j2 * w1 + u[0]) / J0,
            (j2 * w0 - j0 * w2 + u[1]) / J1,
            (j0 * w1 - j1 * w0 + u[2]) / J2,
        )

    def project_flat(self, x):
        # Newton–Schulz steps R ← R(3I − RᵀR)/2 toward the polar factor.  Convergence is
        # quadratic (error ε → about ¾ε²), so one step takes an RK4 drift of ε ≤ 1e-8 to rounding;
        # a second is taken only after a fast, coarse step left a larger drift.  M = RᵀR is
        # symmetric.
        if isinstance(x[0], np.ndarray):
            return self._project_rows(x)
        a, b, c, d, e, f, g, h, i = x[:9]
        for _ in range(_MAX_PROJECTION_STEPS):
            m00 = a * a + d * d + g * g
            m11 = b * b + e * e + h * h
            m22 = c * c + f * f + i * i
            m01 = a * b + d * e + g * h
            m02 = a * c + d * f + g * i
            m12 = b * c + e * f + h * i
            n00, n11, n22 = 1.5 - 0.5 * m00, 1.5 - 0.5 * m11, 1.5 - 0.5 * m22
            n01, n02, n12 = -0.5 * m01, -0.5 * m02, -0.5 * m12
            a, b, c, d, e, f, g, h, i = (
                a * n00 + b * n01 + c * n02,
                a * n01 + b * n11 + c * n12,
                a * n02 + b * n12 + c * n22,
                d * n00 + e * n01 + f * n02,
                d * n01 + e * n11 + f * n12,
                d * n02 + e * n12 + f * n22,
                g * n00 + h * n01 + i * n02,
                g * n01 + h * n11 + i * n12,
                g * n02 + h * n12 + i * n22,
            )
            if max(abs(m00 - 1.0), abs(m11 - 1.0), abs(m22 - 1.0), abs(m01), abs(m02), abs(m12)) < _ONE_STEP_DRIFT:
                break
        return [a, b, c, d, e, f, g, h, i, *x[9:]]

    def _project_rows(self, x):
        """project_flat on component rows: the same sums in the same order, written on (3, 3, N)
        arrays (R[i, j] is row 3i + j), and each rotation stops after its own last step."""
        R = np.array(x[:9]).reshape((3, 3, *np.shape(x[0])))
        eye = np.eye(3).reshape((3, 3) + (1,) * (R.ndim - 2))
        done = np.zeros(R.shape[2:], dtype=bool)
        for _ in range(_MAX_PROJECTION_STEPS):
            # M[j, k] = Σ_i R[i, j] R[i, k], i in order (project_flat's m_jk).
            M = R[0][:, None] * R[0][None, :] + R[1][:, None] * R[1][None, :] + R[2][:, None] * R[2][None, :]
            N = 1.5 * eye - 0.5 * M  # 1.5 − 0.5 m on the diagonal, −0.5 m off it
            # (R N)[i, j] = Σ_k R[i, k] N[k, j], k in order.
            new = R[:, 0, None] * N[0] + R[:, 1, None] * N[1] + R[:, 2, None] * N[2]
            R = np.where(done, R, new)
            done = done | (np.max(np.abs(M - eye), axis=(0, 1)) < _ONE_STEP_DRIFT)
            if done.all():
                break
        return [*R.reshape((9, *R.shape[2:])), *x[9:]]

    def psi_flat(self, x, c):
        # ½ tr(I − R_cᵀR) = (3 − Σ_ij (R_c)_ij R_ij) / 2, written out (hot path).
        return 0.5 * (
            3.0
            - (
                x[0] * c[0]
                + x[1] * c[1]
                + x[2] * c[2]
                + x[3] * c[3]
                + x[4] * c[4]
                + x[5] * c[5]
                + x[6] * c[6]
                + x[7] * c[7]
                + x[8] * c[8]
            )
        )

    def manifold_drift(self, q, v):
        return so3.orthogonality_error(q)

    def clf_weights(self, alpha, epsilon):
        # The paper's CLF, eq. 28: V = ½e_ΩᵀJe_Ω + αΨ + ε e_R·e_Ω.
        return (alpha, epsilon)

    @property
    def metric(self):
        return self._metric

    def psi(self, q, c):
        # ½ tr(I − R_cᵀR) = (3 − Σ_ij (R_c)_ij R_ij) / 2, summed in psi_flat's order.
        q, c = np.broadcast_arrays(q, c)
        total = q[..., 0, 0] * c[..., 0, 0]
        for i, j in ((0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2)):
            total = total + q[..., i, j] * c[..., i, j]
        return 0.5 * (3.0 - total)

    def error_kinematics(self, q, v, point: PointSample) -> ErrorKinematics:
        Rc, omega_c, omega_c_dot = point
        R_err = np.swapaxes(Rc, -1, -2) @ q
        R_err_T = np.swapaxes(R_err, -1, -2)
        trace = np.trace(R_err, axis1=-2, axis2=-1)
        e_R = so3.vee(R_err)  # vee reads the skew part, = ½ vee(R̃ − R̃ᵀ)
        transported = np.matvec(R_err_T, omega_c)
        e_omega = v - transported
        C = 0.5 * (trace[..., None, None] * np.eye(3) - R_err_T)
        transported_accel = np.matvec(R_err_T, omega_c_dot)
        gyro = cross(self.inertia * v, v)
        drift = self._inverse_inertia * gyro + cross(v, transported) - transported_accel
        return ErrorKinematics(
            psi=0.5 * (3.0 - trace),
            e_q=e_R,
            e_v=e_omega,
            e_q_dot=np.matvec(C, e_omega),
            input_matrix=np.broadcast_to(np.diag(self._inverse_inertia), np.shape(q)),
            drift=drift,
            feedforward=-self.inertia * drift,
        )

    def psi_to_distance(self, psi):
        return np.arccos(np.clip(1.0 - np.asarray(psi), -1.0, 1.0))  # Ψ = 1 − cos(rotation angle of R_cᵀR)

    def error_kinematics_flat(self, x, point):
        Rc, wc, wc_dot = point
        R = x[:9]
        W0, W1, W2 = x[9], x[10], x[11]
        # R̃ = R_cᵀR, entries t[i][j] = Σ_k Rc[k][i] R[k][j].
        t = [[Rc[i] * R[j] + Rc[3 + i] * R[3 + j] + Rc[6 + i] * R[6 + j] for j in range(3)] for i in range(3)]
        trace = t[0][0] + t[1][1] + t[2][2]
        e_q = (0.5 * (t[2][1] - t[1][2]), 0.5 * (t[0][2] - t[2][0]), 0.5 * (t[1][0] - t[0][1]))
        # R̃ᵀΩ_c and R̃ᵀΩ̇_c: (R̃ᵀy)_i = Σ_j t[j][i] y_j.
        p0, p1, p2 = (t[0][i] * wc[0] + t[1][i] * wc[1] + t[2][i] * wc[2] for i in range(3))
        s0, s1, s2 = (t[0][i] * wc_dot[0] + t[1][i] * wc_dot[1] + t[2][i] * wc_dot[2] for i in range(3))
        e0, e1, e2 = W0 - p0, W1 - p1, W2 - p2
        # ė_R = C e_Ω with C = ½(tr(R̃) I − R̃ᵀ).
        e_q_dot = tuple(
            0.5 * (trace * e - (t[0][i] * e0 + t[1][i] * e1 + t[2][i] * e2)) for i, e in enumerate((e0, e1, e2))
        )
        J0, J1, J2 = self._inertia_flat
        j0, j1, j2 = J0 * W0, J1 * W1, J2 * W2
        # drift = J⁻¹(JΩ × Ω) + Ω × R̃ᵀΩ_c − R̃ᵀΩ̇_c
        d0 = (j1 * W2 - j2 * W1) / J0 + (W1 * p2 - W2 * p1) - s0
        d1 = (j2 * W0 - j0 * W2) / J1 + (W2 * p0 - W0 * p2) - s1
        d2 = (j0 * W1 - j1 * W0) / J2 + (W0 * p1 - W1 * p0) - s2
        return (0.5 * (3.0 - trace), e_q, (e0, e1, e2), e_q_dot, (d0, d1, d2), (-J0 * d0, -J1 * d1, -J2 * d2))

    def rate_bound_flat(self, x, u, duration):
        # With E = ½ΩᵀJΩ: Ė = Ω·τ (the gyroscopic term does no work) and |Ω|² ≤ 2E/J_min, so
        # d√E/dt ≤ |τ|/√(2 J_min) and |Ω(t)| ≤ √(2E₀/J_min) + |τ| t / J_min.
        J0, J1, J2 = self._inertia_flat
        w0, w1, w2 = x[9], x[10], x[11]
        j_min = min(self._inertia_flat)
        energy_term = sqrt((J0 * w0 * w0 + J1 * w1 * w1 + J2 * w2 * w2) / j_min)
        return energy_term + sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]) * (duration / j_min)

    def input_transpose_flat(self, x, w):
        J0, J1, J2 = self._inertia_flat
        return (w[0] / J0, w[1] / J1, w[2] / J2)

    def region_measure(self, b: float) -> float:
        # Ψ = 1 − cos θ (θ the angle of R̃); the Haar measure of {angle ≤ θ} is (θ − sin θ)/π.
        theta = np.arccos(np.clip(1.0 - b, -1.0, 1.0))
        return float((theta - np.sin(theta)) / np.pi)

    def random_configuration(self, rng, scale: float = 1.0):
        # A uniform unit quaternion gives a Haar-uniform rotation.
        x = rng.normal(size=4)
        w, a, b, c = x / np.linalg.norm(x)
        return np.array(
            [
                [1 - 2 * (b * b + c * c), 2 * (a * b - c * w), 2 * (a * c + b * w)],
                [2 * (a * b + c * w), 1 - 2 * (a * a + c * c), 2 * (b * c - a * w)],
                [2 * (a * c - b * w), 2 * (b * c + a * w), 1 - 2 * (a * a + b * b)],
            ]
        )
