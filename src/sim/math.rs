//! Small fixed-size rigid-body math for the controller, tasks and demonstrators: 3-vectors,
//! row-major 3×3 rotation matrices, unit quaternions (`[w, x, y, z]`, MuJoCo's order; observations
//! convert to robomimic's `[x, y, z, w]`), axis-angle maps, and a tiny dense Cholesky solver.
//! `f64` throughout, as MuJoCo computes.

pub type Vec3 = [f64; 3];
/// Row-major 3×3 matrix.
pub type Mat3 = [f64; 9];
/// Unit quaternion `[w, x, y, z]`.
pub type Quat = [f64; 4];

pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

pub fn mat_vec(m: &Mat3, v: Vec3) -> Vec3 {
    [
        m[0] * v[0] + m[1] * v[1] + m[2] * v[2],
        m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
        m[6] * v[0] + m[7] * v[1] + m[8] * v[2],
    ]
}

pub fn mat_t_vec(m: &Mat3, v: Vec3) -> Vec3 {
    [
        m[0] * v[0] + m[3] * v[1] + m[6] * v[2],
        m[1] * v[0] + m[4] * v[1] + m[7] * v[2],
        m[2] * v[0] + m[5] * v[1] + m[8] * v[2],
    ]
}

pub fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut out = [0.0; 9];
    for r in 0..3 {
        for c in 0..3 {
            out[r * 3 + c] = (0..3).map(|k| a[r * 3 + k] * b[k * 3 + c]).sum();
        }
    }
    out
}

pub fn transpose(m: &Mat3) -> Mat3 {
    [m[0], m[3], m[6], m[1], m[4], m[7], m[2], m[5], m[8]]
}

pub fn quat_mul(a: Quat, b: Quat) -> Quat {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

pub fn quat_conj(q: Quat) -> Quat {
    [q[0], -q[1], -q[2], -q[3]]
}

pub fn quat_from_axis_angle(axis: Vec3, angle: f64) -> Quat {
    let n = norm(axis);
    if n < 1e-12 {
        return [1.0, 0.0, 0.0, 0.0];
    }
    let s = (angle / 2.0).sin() / n;
    [(angle / 2.0).cos(), axis[0] * s, axis[1] * s, axis[2] * s]
}

/// The rotation vector (axis × angle) of `R(v)`.
pub fn quat_from_rotvec(v: Vec3) -> Quat {
    quat_from_axis_angle(v, norm(v))
}

/// Roll-pitch-yaw (URDF convention: `R = Rz(yaw) Ry(pitch) Rx(roll)`) as a quaternion.
pub fn quat_from_rpy(roll: f64, pitch: f64, yaw: f64) -> Quat {
    let qx = quat_from_axis_angle([1.0, 0.0, 0.0], roll);
    let qy = quat_from_axis_angle([0.0, 1.0, 0.0], pitch);
    let qz = quat_from_axis_angle([0.0, 0.0, 1.0], yaw);
    quat_mul(qz, quat_mul(qy, qx))
}

pub fn quat_to_mat(q: Quat) -> Mat3 {
    let [w, x, y, z] = q;
    [
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    ]
}

pub fn mat_to_quat(m: &Mat3) -> Quat {
    let trace = m[0] + m[4] + m[8];
    let q = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        [0.25 * s, (m[7] - m[5]) / s, (m[2] - m[6]) / s, (m[3] - m[1]) / s]
    } else if m[0] > m[4] && m[0] > m[8] {
        let s = (1.0 + m[0] - m[4] - m[8]).sqrt() * 2.0;
        [(m[7] - m[5]) / s, 0.25 * s, (m[1] + m[3]) / s, (m[2] + m[6]) / s]
    } else if m[4] > m[8] {
        let s = (1.0 + m[4] - m[0] - m[8]).sqrt() * 2.0;
        [(m[2] - m[6]) / s, (m[1] + m[3]) / s, 0.25 * s, (m[5] + m[7]) / s]
    } else {
        let s = (1.0 + m[8] - m[0] - m[4]).sqrt() * 2.0;
        [(m[3] - m[1]) / s, (m[2] + m[6]) / s, (m[5] + m[7]) / s, 0.25 * s]
    };
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    [sign * q[0] / n, sign * q[1] / n, sign * q[2] / n, sign * q[3] / n]
}

/// The rotation vector `v` with `R(v) = R`, `|v| ≤ π`.
pub fn rotvec_from_mat(m: &Mat3) -> Vec3 {
    let q = mat_to_quat(m);
    let s = (q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if s < 1e-12 {
        return [0.0; 3];
    }
    let angle = 2.0 * s.atan2(q[0]);
    [q[1] / s * angle, q[2] / s * angle, q[3] / s * angle]
}

/// Orientation error `e` (world frame) that rotates `current` onto `desired`: `R(e)·current ≈
/// desired`. robosuite's OSC uses the cross-product form; the rotation vector agrees with it to
/// first order and stays correct for large errors.
pub fn orientation_error(desired: &Mat3, current: &Mat3) -> Vec3 {
    rotvec_from_mat(&mat_mul(desired, &transpose(current)))
}

/// `[w, x, y, z]` → robomimic's `[x, y, z, w]`.
pub fn quat_to_xyzw(q: Quat) -> [f64; 4] {
    [q[1], q[2], q[3], q[0]]
}

/// Yaw of a rotation about the world z axis (angle of the rotated x axis in the xy plane).
pub fn yaw_of(m: &Mat3) -> f64 {
    m[3].atan2(m[0])
}

/// Wraps an angle to `(-π, π]`.
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

/// In-place Cholesky factorisation of a symmetric positive definite `n×n` row-major matrix
/// (lower triangle). Returns false if the matrix is not positive definite.
pub fn cholesky(a: &mut [f64], n: usize) -> bool {
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        if d <= 0.0 {
            return false;
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / d;
        }
    }
    true
}

/// Solves `L Lᵀ x = b` in place with the factor from [`cholesky`].
pub fn cholesky_solve(l: &[f64], n: usize, b: &mut [f64]) {
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i * n + k] * b[k];
        }
        b[i] = s / l[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= l[k * n + i] * b[k];
        }
        b[i] = s / l[i * n + i];
    }
}

/// Inverse of a symmetric 3×3 matrix, pseudo-inverse-like near singularity (eigenvalues below
/// `eps` relative to the largest are treated as `eps`) so the controller stays bounded.
pub fn sym3_inverse(m: &Mat3) -> Mat3 {
    let det =
        m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) + m[2] * (m[3] * m[7] - m[4] * m[6]);
    let trace = m[0] + m[4] + m[8];
    // Regularise when the matrix is badly conditioned (near a singular arm configuration).
    let floor = 1e-9 * trace.abs().max(1e-12).powi(3);
    let (m, det) = if det.abs() < floor {
        let eps = 1e-3 * trace.abs().max(1e-9);
        let r = [m[0] + eps, m[1], m[2], m[3], m[4] + eps, m[5], m[6], m[7], m[8] + eps];
        let d = r[0] * (r[4] * r[8] - r[5] * r[7]) - r[1] * (r[3] * r[8] - r[5] * r[6])
            + r[2] * (r[3] * r[7] - r[4] * r[6]);
        (r, d)
    } else {
        (*m, det)
    };
    let inv_det = 1.0 / det;
    [
        (m[4] * m[8] - m[5] * m[7]) * inv_det,
        (m[2] * m[7] - m[1] * m[8]) * inv_det,
        (m[1] * m[5] - m[2] * m[4]) * inv_det,
        (m[5] * m[6] - m[3] * m[8]) * inv_det,
        (m[0] * m[8] - m[2] * m[6]) * inv_det,
        (m[2] * m[3] - m[0] * m[5]) * inv_det,
        (m[3] * m[7] - m[4] * m[6]) * inv_det,
        (m[1] * m[6] - m[0] * m[7]) * inv_det,
        (m[0] * m[4] - m[1] * m[3]) * inv_det,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
    }

    #[test]
    fn quaternion_matrix_round_trip_and_rotvec() {
        let q = quat_from_rpy(0.3, -0.7, 2.1);
        let m = quat_to_mat(q);
        assert!(close(&mat_to_quat(&m), &q, 1e-12) || close(&mat_to_quat(&m), &q.map(|x| -x), 1e-12));
        let v = [0.2, -0.5, 1.1];
        let r = quat_to_mat(quat_from_rotvec(v));
        assert!(close(&rotvec_from_mat(&r), &v, 1e-12));
        let e = orientation_error(&r, &quat_to_mat([1.0, 0.0, 0.0, 0.0]));
        assert!(close(&e, &v, 1e-12));
    }

    #[test]
    fn cholesky_solves_spd_system() {
        let a = [4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 2.0];
        let mut l = a;
        assert!(cholesky(&mut l, 3));
        let mut x = [1.0, 2.0, 3.0];
        cholesky_solve(&l, 3, &mut x);
        let back = mat_vec(&a, x);
        assert!(close(&back, &[1.0, 2.0, 3.0], 1e-12));
        let inv = sym3_inverse(&a);
        assert!(close(&mat_vec(&inv, [1.0, 2.0, 3.0]), &x, 1e-12));
    }
}
