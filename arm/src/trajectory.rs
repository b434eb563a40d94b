//! Time-parameterised joint trajectories: each segment a trapezoidal velocity profile shared by
//! all six joints (they start and stop together), scaled so that no joint exceeds its speed or
//! acceleration limit. The same profile as URScript's `movej` with `a` and `v` on the leading axis.

use crate::kinematics::Joints;

/// Speed and acceleration limits, per joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Largest joint speed, rad/s.
    pub velocity: Joints,
    /// Largest joint acceleration, rad/s².
    pub acceleration: Joints,
}

impl Limits {
    /// The same limits on every joint.
    pub fn uniform(velocity: f64, acceleration: f64) -> Self {
        Self {
            velocity: [velocity; 6],
            acceleration: [acceleration; 6],
        }
    }
}

/// One joint move from rest to rest.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// What the move does (`approach`, `descend`, ...).
    pub label: &'static str,
    /// Joints at the start.
    pub start: Joints,
    /// Joints at the end.
    pub end: Joints,
    /// Peak of the path parameter's speed, 1/s.
    s_velocity: f64,
    /// Path parameter acceleration, 1/s².
    s_acceleration: f64,
    /// Time spent accelerating (and decelerating), seconds.
    t_accel: f64,
    /// Duration, seconds.
    duration: f64,
}

impl Segment {
    /// The fastest synchronised move from `start` to `end` within `limits`.
    pub fn new(label: &'static str, start: Joints, end: Joints, limits: &Limits) -> Self {
        let mut vs = f64::INFINITY;
        let mut a_s = f64::INFINITY;
        for j in 0..6 {
            let d = (end[j] - start[j]).abs();
            if d > 1e-12 {
                vs = vs.min(limits.velocity[j] / d);
                a_s = a_s.min(limits.acceleration[j] / d);
            }
        }
        if !vs.is_finite() || !a_s.is_finite() || vs <= 0.0 || a_s <= 0.0 {
            return Self {
                label,
                start,
                end,
                s_velocity: 0.0,
                s_acceleration: 0.0,
                t_accel: 0.0,
                duration: 0.0,
            };
        }
        // The path parameter s goes 0 -> 1; a triangle when it cannot reach its top speed.
        let (t_accel, duration, peak) = if vs * vs / a_s >= 1.0 {
            let ta = (1.0 / a_s).sqrt();
            (ta, 2.0 * ta, a_s * ta)
        } else {
            let ta = vs / a_s;
            (ta, 2.0 * ta + (1.0 - vs * ta) / vs, vs)
        };
        Self {
            label,
            start,
            end,
            s_velocity: peak,
            s_acceleration: a_s,
            t_accel,
            duration,
        }
    }

    /// Duration, seconds.
    pub fn duration_s(&self) -> f64 {
        self.duration
    }

    /// Peak speed and acceleration of the joint that moves farthest: URScript's `v` and `a` of
    /// the `movej` that reproduces this segment.
    pub fn leading_axis(&self) -> (f64, f64) {
        let d = (0..6)
            .map(|j| (self.end[j] - self.start[j]).abs())
            .fold(0.0, f64::max);
        (d * self.s_velocity, d * self.s_acceleration)
    }

    /// Path parameter, its speed and its acceleration at `t` seconds into the segment.
    fn profile(&self, t: f64) -> (f64, f64, f64) {
        if self.duration <= 0.0 {
            return (1.0, 0.0, 0.0);
        }
        let t = t.clamp(0.0, self.duration);
        let (a, v, ta, tt) = (
            self.s_acceleration,
            self.s_velocity,
            self.t_accel,
            self.duration,
        );
        if t < ta {
            (0.5 * a * t * t, a * t, a)
        } else if t <= tt - ta {
            (0.5 * a * ta * ta + v * (t - ta), v, 0.0)
        } else {
            let r = tt - t;
            (1.0 - 0.5 * a * r * r, a * r, -a)
        }
    }

    /// Joint positions, speeds and accelerations at `t` seconds into the segment.
    pub fn sample(&self, t: f64) -> (Joints, Joints, Joints) {
        let (s, sd, sdd) = self.profile(t);
        let mut q = [0.0; 6];
        let mut qd = [0.0; 6];
        let mut qdd = [0.0; 6];
        for j in 0..6 {
            let d = self.end[j] - self.start[j];
            q[j] = self.start[j] + d * s;
            qd[j] = d * sd;
            qdd[j] = d * sdd;
        }
        if t >= self.duration {
            q = self.end;
        }
        (q, qd, qdd)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(seg: &Segment, limits: &Limits) {
        let n = 2000;
        let mut prev = seg.start;
        for i in 0..=n {
            let t = seg.duration_s() * f64::from(i) / f64::from(n);
            let (q, qd, qdd) = seg.sample(t);
            for j in 0..6 {
                assert!(
                    qd[j].abs() <= limits.velocity[j] * (1.0 + 1e-9),
                    "{j} speed {}",
                    qd[j]
                );
                assert!(
                    qdd[j].abs() <= limits.acceleration[j] * (1.0 + 1e-9),
                    "{j} accel {}",
                    qdd[j]
                );
                // Each joint moves monotonically towards its target: no overshoot.
                let d = seg.end[j] - seg.start[j];
                assert!((q[j] - prev[j]) * d >= -1e-12);
            }
            prev = q;
        }
        assert_eq!(seg.sample(seg.duration_s()).0, seg.end);
        assert_eq!(seg.sample(0.0).0, seg.start);
        let (_, v0, _) = seg.sample(0.0);
        let (_, v1, _) = seg.sample(seg.duration_s());
        assert!(
            v0.iter().chain(v1.iter()).all(|v| v.abs() < 1e-9),
            "rest to rest"
        );
    }

    #[test]
    fn long_moves_cruise_at_the_speed_limit() {
        let limits = Limits::uniform(1.05, 1.4);
        let seg = Segment::new("t", [0.0; 6], [2.0, -1.0, 0.5, 0.0, 0.0, 0.3], &limits);
        check(&seg, &limits);
        // Leading joint: 2 rad at 1.05 rad/s with 1.4 rad/s² ramps.
        let ta = 1.05 / 1.4;
        let expected = 2.0 * ta + (2.0 - 1.05 * ta) / 1.05;
        assert!((seg.duration_s() - expected).abs() < 1e-9);
        let (_, qd, _) = seg.sample(seg.duration_s() / 2.0);
        assert!((qd[0] - 1.05).abs() < 1e-9);
    }

    #[test]
    fn short_moves_are_triangular_and_per_joint_limits_hold() {
        let limits = Limits {
            velocity: [1.0, 1.0, 1.0, 2.0, 2.0, 0.2],
            acceleration: [1.0, 1.0, 1.0, 3.0, 3.0, 0.5],
        };
        let seg = Segment::new("t", [0.0; 6], [0.1, 0.05, -0.02, 0.3, 0.0, 0.1], &limits);
        check(&seg, &limits);
        let seg = Segment::new("t", [0.0; 6], [3.0, 0.0, 0.0, -3.0, 1.0, 2.0], &limits);
        check(&seg, &limits);
    }

    #[test]
    fn a_null_move_takes_no_time() {
        let limits = Limits::uniform(1.0, 1.0);
        let seg = Segment::new("t", [0.5; 6], [0.5; 6], &limits);
        assert_eq!(seg.duration_s(), 0.0);
        assert_eq!(seg.sample(0.0).0, [0.5; 6]);
    }
}
