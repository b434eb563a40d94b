//! Kinematics of a Universal Robots UR5e from its published DH parameters: forward kinematics,
//! the closed-form inverse (up to eight solutions), joint limits, and the choice of the solution
//! closest to the current joints.

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use urs_protocol::Pose;

/// Joint angles, radians, base to wrist 3.
pub type Joints = [f64; 6];

/// A homogeneous transform (row-major 4x4).
pub type Transform = [[f64; 4]; 4];

/// Why a pose has no inverse-kinematics solution.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    /// The wrist centre lies inside the cylinder around the base axis that the shoulder offset excludes.
    #[error("wrist centre {radius_m:.3} m from the base axis, closer than the shoulder offset {min_m:.4} m")]
    TooClose { radius_m: f64, min_m: f64 },
    /// The target is beyond the arm's reach.
    #[error("target out of reach: needs {needed_m:.3} m between shoulder and wrist, the arm spans {reach_m:.3} m")]
    TooFar { needed_m: f64, reach_m: f64 },
    /// The orientation cannot be met at this position.
    #[error("orientation not reachable at this position")]
    Orientation,
    /// Every solution violates a joint limit.
    #[error("all {solutions} solutions violate the joint limits")]
    JointLimits { solutions: usize },
    /// A coordinate is NaN or infinite.
    #[error("non-finite target")]
    NonFinite,
}

/// DH parameters (standard convention) and joint limits of a 6-axis UR arm.
#[derive(Debug, Clone, PartialEq)]
pub struct UrKinematics {
    /// Link offsets d1..d6, metres.
    pub d: [f64; 6],
    /// Link lengths a1..a6, metres.
    pub a: [f64; 6],
    /// Link twists alpha1..alpha6, radians.
    pub alpha: [f64; 6],
    /// Lower joint limits, radians.
    pub lower: Joints,
    /// Upper joint limits, radians.
    pub upper: Joints,
    /// Tool centre point along the flange's z axis, metres (the gripper's length).
    pub tool_m: f64,
}

impl UrKinematics {
    /// A UR5e (Universal Robots' published DH parameters) with a tool of `tool_m` metres.
    /// Every joint turns ±360°, except the elbow, held to ±180° since beyond it the arm hits itself.
    pub fn ur5e(tool_m: f64) -> Self {
        Self {
            d: [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996],
            a: [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0],
            alpha: [FRAC_PI_2, 0.0, 0.0, FRAC_PI_2, -FRAC_PI_2, 0.0],
            lower: [-TAU, -TAU, -PI, -TAU, -TAU, -TAU],
            upper: [TAU, TAU, PI, TAU, TAU, TAU],
            tool_m,
        }
    }

    fn link(&self, i: usize, theta: f64) -> Transform {
        dh(theta, self.d[i], self.a[i], self.alpha[i])
    }

    /// The flange pose for joint angles `q`.
    pub fn forward_flange(&self, q: &Joints) -> Transform {
        let mut t = identity();
        for (i, qi) in q.iter().enumerate() {
            t = mul(&t, &self.link(i, *qi));
        }
        t
    }

    /// The tool-centre-point pose for joint angles `q`.
    pub fn forward(&self, q: &Joints) -> Transform {
        mul(&self.forward_flange(q), &translation(0.0, 0.0, self.tool_m))
    }

    /// Every solution (up to eight, angles in (-π, π]) placing the tool centre point at `target`,
    /// joint limits not applied. `q6_hint` is used for wrist 3 at the wrist singularity.
    pub fn inverse_all(&self, target: &Transform, q6_hint: f64) -> Result<Vec<Joints>, IkError> {
        if target.iter().flatten().any(|v| !v.is_finite()) {
            return Err(IkError::NonFinite);
        }
        let t06 = mul(target, &translation(0.0, 0.0, -self.tool_m));
        let (d4, d6) = (self.d[3], self.d[5]);
        let (a2, a3) = (self.a[1], self.a[2]);
        // Wrist-2 centre: back from the flange along its z axis.
        let p05 = [
            t06[0][3] - d6 * t06[0][2],
            t06[1][3] - d6 * t06[1][2],
            t06[2][3] - d6 * t06[2][2],
        ];
        let r = p05[0].hypot(p05[1]);
        if r < d4.abs() {
            return Err(IkError::TooClose {
                radius_m: r,
                min_m: d4.abs(),
            });
        }
        let psi = p05[1].atan2(p05[0]);
        let phi = (d4 / r).clamp(-1.0, 1.0).acos();
        let t60 = rigid_inverse(&t06);
        let mut out = Vec::with_capacity(8);
        let mut worst_reach: Option<f64> = None;
        for q1 in [psi + phi + FRAC_PI_2, psi - phi + FRAC_PI_2] {
            let (s1, c1) = q1.sin_cos();
            let c5 = (t06[0][3] * s1 - t06[1][3] * c1 - d4) / d6;
            if c5.abs() > 1.0 + 1e-9 {
                continue;
            }
            let a5 = c5.clamp(-1.0, 1.0).acos();
            for q5 in [a5, -a5] {
                let s5 = q5.sin();
                let q6 = if s5.abs() < 1e-9 {
                    q6_hint
                } else {
                    ((-t60[1][0] * s1 + t60[1][1] * c1) / s5)
                        .atan2((t60[0][0] * s1 - t60[0][1] * c1) / s5)
                };
                let t14 = mul(
                    &mul(&rigid_inverse(&self.link(0, q1)), &t06),
                    &rigid_inverse(&mul(&self.link(4, q5), &self.link(5, q6))),
                );
                // Wrist-1 centre in frame 1: back along frame 4's y axis by d4.
                let px = t14[0][3] - d4 * t14[0][1];
                let py = t14[1][3] - d4 * t14[1][1];
                let len = px.hypot(py);
                let c3 = (len * len - a2 * a2 - a3 * a3) / (2.0 * a2 * a3);
                if c3.abs() > 1.0 + 1e-9 {
                    worst_reach = Some(worst_reach.map_or(len, |w: f64| w.min(len)));
                    continue;
                }
                let a3ang = c3.clamp(-1.0, 1.0).acos();
                for q3 in [a3ang, -a3ang] {
                    let q2 = (-py).atan2(-px) - (-a3 * q3.sin() / len).clamp(-1.0, 1.0).asin();
                    let t13 = mul(&self.link(1, q2), &self.link(2, q3));
                    let t34 = mul(&rigid_inverse(&t13), &t14);
                    let q4 = t34[1][0].atan2(t34[0][0]);
                    out.push([q1, q2, q3, q4, q5, q6].map(wrap));
                }
            }
        }
        if out.is_empty() {
            if let Some(needed) = worst_reach {
                return Err(IkError::TooFar {
                    needed_m: needed,
                    reach_m: (a2.abs() + a3.abs()),
                });
            }
            return Err(IkError::Orientation);
        }
        Ok(out)
    }

    /// The solution within the joint limits closest to `current` (each joint taken at the turn,
    /// ±2π, nearest to its current angle).
    pub fn inverse(&self, target: &Transform, current: &Joints) -> Result<Joints, IkError> {
        let all = self.inverse_all(target, current[5])?;
        let n = all.len();
        let mut best: Option<(f64, Joints)> = None;
        for sol in all {
            let mut q = [0.0; 6];
            let mut ok = true;
            for j in 0..6 {
                match self.nearest_turn(j, sol[j], current[j]) {
                    Some(v) => q[j] = v,
                    None => ok = false,
                }
            }
            if !ok {
                continue;
            }
            // Staying on the current elbow and wrist branch keeps joint moves from sweeping the
            // tool through the arm's own volume; a branch change costs more than any in-branch move.
            let flip = |j: usize| {
                current[j].sin().abs() > 1e-3 && q[j].sin().signum() != current[j].sin().signum()
            };
            let penalty = if flip(2) || flip(4) { 1e3 } else { 0.0 };
            let cost: f64 = penalty
                + q.iter()
                    .zip(current)
                    .map(|(a, b)| (a - b).powi(2))
                    .sum::<f64>();
            if best.as_ref().is_none_or(|(c, _)| cost < *c) {
                best = Some((cost, q));
            }
        }
        best.map(|(_, q)| q)
            .ok_or(IkError::JointLimits { solutions: n })
    }

    fn nearest_turn(&self, j: usize, angle: f64, current: f64) -> Option<f64> {
        let mut best: Option<f64> = None;
        for k in -2..=2 {
            let v = angle + f64::from(k) * TAU;
            if v < self.lower[j] || v > self.upper[j] {
                continue;
            }
            if best.is_none_or(|b| (v - current).abs() < (b - current).abs()) {
                best = Some(v);
            }
        }
        best
    }

    /// Whether every joint is within its limits.
    pub fn within_limits(&self, q: &Joints) -> bool {
        (0..6).all(|j| q[j] >= self.lower[j] && q[j] <= self.upper[j])
    }
}

/// The tool pose of a top-down grasp at `pose`: tool z pointing down, turned by the pose's yaw.
pub fn top_down(pose: &Pose) -> Transform {
    let (s, c) = pose.yaw_rad.sin_cos();
    [
        [c, s, 0.0, pose.x_m],
        [s, -c, 0.0, pose.y_m],
        [0.0, 0.0, -1.0, pose.z_m],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// The position part of a transform.
pub fn position(t: &Transform) -> [f64; 3] {
    [t[0][3], t[1][3], t[2][3]]
}

/// Distance between the positions of two transforms, metres.
pub fn position_error(a: &Transform, b: &Transform) -> f64 {
    let (pa, pb) = (position(a), position(b));
    ((pa[0] - pb[0]).powi(2) + (pa[1] - pb[1]).powi(2) + (pa[2] - pb[2]).powi(2)).sqrt()
}

/// Rotation angle between the orientations of two transforms, radians.
pub fn rotation_error(a: &Transform, b: &Transform) -> f64 {
    // trace(Ra^T Rb) = 1 + 2 cos(angle)
    let mut tr = 0.0;
    for i in 0..3 {
        for k in 0..3 {
            tr += a[k][i] * b[k][i];
        }
    }
    ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos()
}

fn wrap(a: f64) -> f64 {
    let mut v = a % TAU;
    if v > PI {
        v -= TAU;
    } else if v <= -PI {
        v += TAU;
    }
    v
}

fn dh(theta: f64, d: f64, a: f64, alpha: f64) -> Transform {
    let (st, ct) = theta.sin_cos();
    let (sa, ca) = alpha.sin_cos();
    [
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

fn identity() -> Transform {
    let mut t = [[0.0; 4]; 4];
    for (i, row) in t.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    t
}

fn translation(x: f64, y: f64, z: f64) -> Transform {
    let mut t = identity();
    t[0][3] = x;
    t[1][3] = y;
    t[2][3] = z;
    t
}

/// Product of two transforms.
pub fn mul(a: &Transform, b: &Transform) -> Transform {
    let mut out = [[0.0; 4]; 4];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

fn rigid_inverse(t: &Transform) -> Transform {
    let mut out = identity();
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = t[j][i];
        }
    }
    for i in 0..3 {
        out[i][3] = -(0..3).map(|k| t[k][i] * t[k][3]).sum::<f64>();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// xorshift64*: a seeded, dependency-free source of test poses.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
        }
        fn range(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.next()
        }
    }

    #[test]
    fn every_ik_solution_reproduces_random_poses() {
        // Poses from random joint angles are reachable by construction, in any orientation.
        let k = UrKinematics::ur5e(0.15);
        let mut rng = Rng(0x5eed_0006);
        let (mut checked, mut worst_pos, mut worst_rot) = (0, 0.0f64, 0.0f64);
        for _ in 0..2000 {
            let q: Joints = std::array::from_fn(|_| rng.range(-PI, PI));
            let target = k.forward(&q);
            let Ok(all) = k.inverse_all(&target, q[5]) else {
                panic!("no solution for a pose made by forward kinematics: {q:?}");
            };
            for sol in all {
                let back = k.forward(&sol);
                worst_pos = worst_pos.max(position_error(&back, &target));
                worst_rot = worst_rot.max(rotation_error(&back, &target));
                checked += 1;
            }
        }
        assert!(checked >= 2000 * 2, "{checked} solutions");
        assert!(worst_pos < 1e-4, "worst position error {worst_pos} m");
        assert!(worst_rot < 1e-6, "worst rotation error {worst_rot} rad");
        eprintln!("ik: {checked} solutions, worst position error {worst_pos:.3e} m, worst rotation error {worst_rot:.3e} rad");
    }

    #[test]
    fn top_down_table_poses_round_trip_within_a_tenth_of_a_millimetre() {
        let k = UrKinematics::ur5e(0.15);
        let mut rng = Rng(42);
        let mut current: Joints = [0.0, -FRAC_PI_2, FRAC_PI_2, -FRAC_PI_2, -FRAC_PI_2, 0.0];
        let mut worst = 0.0f64;
        for _ in 0..1000 {
            let r = rng.range(0.25, 0.75);
            let th = rng.range(-PI, PI);
            let pose = Pose {
                x_m: r * th.cos(),
                y_m: r * th.sin(),
                z_m: rng.range(0.0, 0.3),
                yaw_rad: rng.range(-PI, PI),
            };
            let target = top_down(&pose);
            let q = k.inverse(&target, &current).unwrap();
            assert!(k.within_limits(&q));
            let back = k.forward(&q);
            worst = worst.max(position_error(&back, &target));
            assert!(rotation_error(&back, &target) < 1e-6);
            current = q;
        }
        assert!(worst < 1e-4, "worst {worst} m");
    }

    #[test]
    fn the_closest_solution_is_chosen() {
        let k = UrKinematics::ur5e(0.15);
        let q0: Joints = [0.3, -1.2, 1.4, -1.8, -1.57, 0.2];
        let target = k.forward(&q0);
        let q = k.inverse(&target, &q0).unwrap();
        for j in 0..6 {
            assert!(
                (q[j] - q0[j]).abs() < 1e-6,
                "joint {j}: {} vs {}",
                q[j],
                q0[j]
            );
        }
        // Seeded a full turn away on the base, the base stays on that turn.
        let mut seed = q0;
        seed[0] -= TAU;
        let q = k.inverse(&target, &seed).unwrap();
        assert!((q[0] - seed[0]).abs() < 1e-6);
    }

    #[test]
    fn unreachable_poses_are_rejected_with_a_reason() {
        let k = UrKinematics::ur5e(0.15);
        let far = top_down(&Pose {
            x_m: 1.5,
            y_m: 0.0,
            z_m: 0.0,
            yaw_rad: 0.0,
        });
        let e = k.inverse(&far, &[0.0; 6]).unwrap_err();
        assert!(matches!(e, IkError::TooFar { .. }), "{e}");
        assert!(e.to_string().contains("out of reach"), "{e}");
        let axis = top_down(&Pose {
            x_m: 0.0,
            y_m: 0.05,
            z_m: 0.2,
            yaw_rad: 0.0,
        });
        let e = k.inverse(&axis, &[0.0; 6]).unwrap_err();
        assert!(matches!(e, IkError::TooClose { .. }), "{e}");
        let mut nan = far;
        nan[0][3] = f64::NAN;
        assert_eq!(k.inverse(&nan, &[0.0; 6]), Err(IkError::NonFinite));
    }

    #[test]
    fn joint_limits_exclude_solutions() {
        // With the elbow locked near zero, no solution of a bent-elbow pose is allowed.
        let mut k = UrKinematics::ur5e(0.15);
        let q0: Joints = [0.3, -1.2, 1.4, -1.8, -1.57, 0.2];
        let target = k.forward(&q0);
        k.lower[2] = -0.1;
        k.upper[2] = 0.1;
        let e = k.inverse(&target, &q0).unwrap_err();
        assert!(matches!(e, IkError::JointLimits { .. }), "{e}");
    }

    #[test]
    fn forward_kinematics_matches_the_published_zero_pose() {
        // At zero angles a UR arm lies stretched along -x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5.
        let k = UrKinematics::ur5e(0.0);
        let p = position(&k.forward(&[0.0; 6]));
        assert!((p[0] - (-0.425 - 0.3922)).abs() < 1e-12);
        assert!((p[1] - (-(0.1333 + 0.0996))).abs() < 1e-12);
        assert!((p[2] - (0.1625 - 0.0997)).abs() < 1e-12);
    }
}
