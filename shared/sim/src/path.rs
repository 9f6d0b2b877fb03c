//! Planar paths of line and arc segments, parametrised by arc length.
//!
//! Headings are yaws about +z with body +y forward: a yaw of 0 drives along world +y,
//! the forward unit vector is `(-sin yaw, cos yaw)` and the right one `(cos yaw, sin yaw)`.

/// A point on a path with its heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct PathPose {
    /// World x, metres.
    pub x_m: f64,
    /// World y, metres.
    pub y_m: f64,
    /// Heading (yaw, body +y forward), radians.
    pub yaw_rad: f64,
}

impl PathPose {
    /// A pose.
    pub(crate) fn new(x_m: f64, y_m: f64, yaw_rad: f64) -> PathPose {
        PathPose { x_m, y_m, yaw_rad }
    }

    /// Unit vector of travel.
    pub(crate) fn forward(&self) -> [f64; 2] {
        let (s, c) = self.yaw_rad.sin_cos();
        [-s, c]
    }

    /// Unit vector to the right of travel.
    pub(crate) fn right(&self) -> [f64; 2] {
        let (s, c) = self.yaw_rad.sin_cos();
        [c, s]
    }

    /// The pose moved `right_m` to the right and `forward_m` forward, same heading.
    pub(crate) fn offset(&self, right_m: f64, forward_m: f64) -> PathPose {
        let (f, r) = (self.forward(), self.right());
        PathPose {
            x_m: self.x_m + r[0] * right_m + f[0] * forward_m,
            y_m: self.y_m + r[1] * right_m + f[1] * forward_m,
            yaw_rad: self.yaw_rad,
        }
    }
}

/// Where a segment of constant curvature leads after `u_m` metres.
fn advance(start: PathPose, curvature_per_m: f64, u_m: f64) -> PathPose {
    if curvature_per_m.abs() < 1e-12 {
        return start.offset(0.0, u_m);
    }
    let k = curvature_per_m;
    let yaw = start.yaw_rad + k * u_m;
    PathPose {
        x_m: start.x_m + (yaw.cos() - start.yaw_rad.cos()) / k,
        y_m: start.y_m + (yaw.sin() - start.yaw_rad.sin()) / k,
        yaw_rad: yaw,
    }
}

#[derive(Debug, Clone, Copy)]
struct Segment {
    s0_m: f64,
    length_m: f64,
    /// Signed curvature: positive turns left (yaw increases).
    curvature_per_m: f64,
    start: PathPose,
}

/// A path; before its start and past its end it continues straight.
#[derive(Debug, Clone)]
pub(crate) struct Path {
    start: PathPose,
    segments: Vec<Segment>,
    length_m: f64,
}

/// Builds a [`Path`] piece by piece.
#[derive(Debug, Clone)]
pub(crate) struct PathBuilder {
    start: PathPose,
    /// (length, curvature).
    pieces: Vec<(f64, f64)>,
}

impl PathBuilder {
    /// A path starting at `(x, y)` with heading `yaw_rad`.
    pub(crate) fn new(x_m: f64, y_m: f64, yaw_rad: f64) -> PathBuilder {
        PathBuilder {
            start: PathPose::new(x_m, y_m, yaw_rad),
            pieces: Vec::new(),
        }
    }

    /// A straight piece.
    pub(crate) fn line(mut self, length_m: f64) -> PathBuilder {
        if length_m > 0.0 {
            self.pieces.push((length_m, 0.0));
        }
        self
    }

    /// An arc of `radius_m` turning by `angle_rad` (positive: left).
    pub(crate) fn arc(mut self, radius_m: f64, angle_rad: f64) -> PathBuilder {
        if radius_m > 0.0 && angle_rad != 0.0 {
            self.pieces
                .push((radius_m * angle_rad.abs(), angle_rad.signum() / radius_m));
        }
        self
    }

    /// The path.
    pub(crate) fn build(self) -> Path {
        let mut segments = Vec::with_capacity(self.pieces.len());
        let mut pose = self.start;
        let mut s = 0.0;
        for (length_m, curvature_per_m) in self.pieces {
            segments.push(Segment {
                s0_m: s,
                length_m,
                curvature_per_m,
                start: pose,
            });
            pose = advance(pose, curvature_per_m, length_m);
            s += length_m;
        }
        Path {
            start: self.start,
            segments,
            length_m: s,
        }
    }
}

impl Path {
    /// Total length of the segments, metres.
    pub(crate) fn length_m(&self) -> f64 {
        self.length_m
    }

    fn segment_at(&self, s_m: f64) -> Option<&Segment> {
        let i = self.segments.partition_point(|g| g.s0_m <= s_m);
        self.segments.get(i.checked_sub(1)?)
    }

    /// The pose at arc length `s_m` (straight extrapolation outside the path).
    pub(crate) fn pose_at(&self, s_m: f64) -> PathPose {
        if s_m <= 0.0 {
            return self.start.offset(0.0, s_m);
        }
        match self.segment_at(s_m) {
            Some(g) => {
                let u = s_m - g.s0_m;
                if u <= g.length_m {
                    advance(g.start, g.curvature_per_m, u)
                } else {
                    advance(g.start, g.curvature_per_m, g.length_m).offset(0.0, u - g.length_m)
                }
            }
            None => self.start.offset(0.0, s_m),
        }
    }

    /// Signed curvature at `s_m` (0 outside the path), 1/m.
    pub(crate) fn curvature_at(&self, s_m: f64) -> f64 {
        match self.segment_at(s_m) {
            Some(g) if s_m >= 0.0 && s_m - g.s0_m <= g.length_m => g.curvature_per_m,
            _ => 0.0,
        }
    }

    /// The parallel path `right_m` to the right (negative: left).
    pub(crate) fn offset(&self, right_m: f64) -> Path {
        let s = self.start.offset(right_m, 0.0);
        let mut b = PathBuilder::new(s.x_m, s.y_m, s.yaw_rad);
        for g in &self.segments {
            let k = g.curvature_per_m;
            let scale = 1.0 + k * right_m;
            if k == 0.0 || scale <= 0.0 {
                b.pieces.push((g.length_m, k));
            } else {
                b.pieces.push((g.length_m * scale, k / scale));
            }
        }
        b.build()
    }

    /// The same curve driven the other way.
    pub(crate) fn reversed(&self) -> Path {
        let end = self.pose_at(self.length_m);
        let mut b = PathBuilder::new(end.x_m, end.y_m, end.yaw_rad + std::f64::consts::PI);
        for g in self.segments.iter().rev() {
            b.pieces.push((g.length_m, -g.curvature_per_m));
        }
        b.build()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn close(a: PathPose, x: f64, y: f64, yaw: f64) -> bool {
        (a.x_m - x).abs() < 1e-9
            && (a.y_m - y).abs() < 1e-9
            && ((a.yaw_rad - yaw + PI).rem_euclid(2.0 * PI) - PI).abs() < 1e-9
    }

    #[test]
    fn a_right_turn_ends_heading_plus_x() {
        // North along x = 1.75, then a right turn of radius 9 onto heading +x.
        let p = PathBuilder::new(1.75, 0.0, 0.0)
            .line(10.0)
            .arc(9.0, -FRAC_PI_2)
            .line(5.0)
            .build();
        assert!(close(p.pose_at(10.0), 1.75, 10.0, 0.0));
        assert!(close(
            p.pose_at(10.0 + 9.0 * FRAC_PI_2),
            10.75,
            19.0,
            -FRAC_PI_2
        ));
        assert!(close(
            p.pose_at(p.length_m() + 2.0),
            17.75,
            19.0,
            -FRAC_PI_2
        ));
        assert!(close(p.pose_at(-3.0), 1.75, -3.0, 0.0));
        assert!((p.curvature_at(12.0) + 1.0 / 9.0).abs() < 1e-12);
        assert_eq!(p.curvature_at(5.0), 0.0);
        // Forward at yaw 0 is +y, right is +x.
        let f = PathPose::new(0.0, 0.0, 0.0).forward();
        assert!((f[0]).abs() < 1e-12 && (f[1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn offset_and_reversed_paths_stay_parallel() {
        let p = PathBuilder::new(0.0, 0.0, 0.3)
            .line(20.0)
            .arc(50.0, 0.8)
            .arc(30.0, -1.1)
            .line(10.0)
            .build();
        let q = p.offset(3.0);
        let r = q.reversed();
        for i in 0..=50 {
            let s = p.length_m() * i as f64 / 50.0;
            let a = p.pose_at(s);
            // The offset path passes 3 m to the right of every point of p.
            let b = a.offset(3.0, 0.0);
            let best = (0..=2000)
                .map(|k| {
                    let c = q.pose_at(q.length_m() * k as f64 / 2000.0);
                    (c.x_m - b.x_m).hypot(c.y_m - b.y_m)
                })
                .fold(f64::MAX, f64::min);
            assert!(best < 0.1, "s {s}: {best}");
        }
        let e = q.pose_at(q.length_m());
        assert!(close(r.pose_at(0.0), e.x_m, e.y_m, e.yaw_rad + PI));
        let s0 = q.pose_at(0.0);
        assert!(close(
            r.pose_at(r.length_m()),
            s0.x_m,
            s0.y_m,
            s0.yaw_rad + PI
        ));
    }
}
