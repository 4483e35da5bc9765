//! Line extraction from an ordered planar scan: split-and-merge, then the weighted line fit of
//! Pfister, Roumeliotis & Burdick (2003) in polar form, with each point's covariance from the range
//! and bearing noise. Pure: points in, lines out (REFERENCE.md §5 has the defaults).
//!
//! A line is `x cos(alpha) + y sin(alpha) = r` with r >= 0: alpha is the direction of the normal from
//! the origin of the points' frame toward the line, r the distance from that origin.

use nalgebra::{Matrix2, Vector2};

/// One return of the scan, in the frame the lines are fitted in (here the world's horizontal plane).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanPoint {
    pub xy: Vector2<f64>,
    /// Unit direction of the beam in the same frame (the range noise acts along it).
    pub beam: Vector2<f64>,
    pub range_m: f64,
    /// Beam index in the scan (for gap checks across dropped beams).
    pub index: usize,
}

/// The line extraction's thresholds and noise: `[perception]` of the configuration.
pub type LineParams = brace_core::config::PerceptionConfig;

/// A fitted line with its support.
#[derive(Debug, Clone, PartialEq)]
pub struct Line {
    pub alpha_rad: f64,
    pub r_m: f64,
    /// Covariance of (r, alpha): [[var r, cov], [cov, var alpha]].
    pub covariance: Matrix2<f64>,
    /// The first and last supporting points projected onto the line.
    pub start: Vector2<f64>,
    pub end: Vector2<f64>,
    pub points: usize,
    /// Root mean square distance of the supporting points from the line, m.
    pub rms_residual_m: f64,
}

impl Line {
    pub fn normal(&self) -> Vector2<f64> {
        Vector2::new(self.alpha_rad.cos(), self.alpha_rad.sin())
    }
    pub fn length_m(&self) -> f64 {
        (self.end - self.start).norm()
    }
    /// Signed distance of `p` from the line (positive beyond it, seen from the origin).
    pub fn signed_distance(&self, p: &Vector2<f64>) -> f64 {
        p.dot(&self.normal()) - self.r_m
    }
}

fn normalise(alpha: f64, r: f64) -> (f64, f64) {
    let (alpha, r) = if r < 0.0 { (alpha + std::f64::consts::PI, -r) } else { (alpha, r) };
    (alpha.sin().atan2(alpha.cos()), r)
}

/// Distance of `p` from the line through `a` and `b`.
fn chord_distance(p: &Vector2<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    let d = b - a;
    let n = d.norm();
    if n < 1e-12 { (p - a).norm() } else { (d.x * (p.y - a.y) - d.y * (p.x - a.x)).abs() / n }
}

/// Total least squares with weights: the line minimising sum w_i d_i^2.
fn weighted_tls(points: &[ScanPoint], weights: &[f64]) -> (f64, f64) {
    let sw: f64 = weights.iter().sum();
    let mean = points.iter().zip(weights).fold(Vector2::zeros(), |acc, (p, w)| acc + p.xy * *w) / sw;
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for (p, w) in points.iter().zip(weights) {
        let d = p.xy - mean;
        sxx += w * d.x * d.x;
        syy += w * d.y * d.y;
        sxy += w * d.x * d.y;
    }
    // The normal is the scatter matrix's eigenvector of the smaller eigenvalue.
    let alpha = 0.5 * (-2.0 * sxy).atan2(syy - sxx);
    let r = mean.x * alpha.cos() + mean.y * alpha.sin();
    normalise(alpha, r)
}

/// Variance of a point along the line's normal `n`, from its range and bearing noise.
fn normal_variance(p: &ScanPoint, n: &Vector2<f64>, params: &LineParams) -> f64 {
    let across = Vector2::new(-p.beam.y, p.beam.x);
    let range_part = params.range_std_m * p.beam.dot(n);
    let bearing_part = p.range_m * params.bearing_std_rad * across.dot(n);
    (range_part * range_part + bearing_part * bearing_part).max(1e-12)
}

/// The Pfister fit of `points`: iterated weighted total least squares (weights from each point's
/// variance along the current normal) and the covariance of (r, alpha) from the weighted normal
/// equations.
pub fn fit_line(points: &[ScanPoint], params: &LineParams) -> Option<Line> {
    if points.len() < 2 {
        return None;
    }
    let mut weights = vec![1.0; points.len()];
    let (mut alpha, mut r) = weighted_tls(points, &weights);
    for _ in 0..20 {
        let n = Vector2::new(alpha.cos(), alpha.sin());
        for (w, p) in weights.iter_mut().zip(points) {
            *w = 1.0 / normal_variance(p, &n, params);
        }
        let (a2, r2) = weighted_tls(points, &weights);
        let da = (a2 - alpha).sin().abs();
        let done = da < params.fit_tolerance && (r2 - r).abs() < params.fit_tolerance;
        (alpha, r) = (a2, r2);
        if done {
            break;
        }
    }
    let n = Vector2::new(alpha.cos(), alpha.sin());
    // d_i = x_i cos a + y_i sin a - r: gradient (-1, -x_i sin a + y_i cos a) in (r, a).
    let mut info = Matrix2::zeros();
    let mut sq = 0.0;
    for p in points {
        let w = 1.0 / normal_variance(p, &n, params);
        let g = Vector2::new(-1.0, -p.xy.x * alpha.sin() + p.xy.y * alpha.cos());
        info += g * g.transpose() * w;
        let d = p.xy.dot(&n) - r;
        sq += d * d;
    }
    let covariance = info.try_inverse().unwrap_or_else(|| Matrix2::from_diagonal_element(f64::INFINITY));
    let project = |p: &Vector2<f64>| p - n * (p.dot(&n) - r);
    Some(Line {
        alpha_rad: alpha,
        r_m: r,
        covariance,
        start: project(&points[0].xy),
        end: project(&points[points.len() - 1].xy),
        points: points.len(),
        rms_residual_m: (sq / points.len() as f64).sqrt(),
    })
}

/// Splits `points[lo..hi]` recursively where a point lies too far from the chord.
fn split(points: &[ScanPoint], lo: usize, hi: usize, params: &LineParams, out: &mut Vec<(usize, usize)>) {
    if hi - lo < 3 {
        out.push((lo, hi));
        return;
    }
    let (a, b) = (points[lo].xy, points[hi - 1].xy);
    let (mut worst, mut at) = (0.0, lo);
    for (i, p) in points.iter().enumerate().take(hi - 1).skip(lo + 1) {
        let d = chord_distance(&p.xy, &a, &b);
        if d > worst {
            (worst, at) = (d, i);
        }
    }
    if worst > params.min_split_dist_m {
        split(points, lo, at + 1, params, out);
        split(points, at, hi, params, out);
    } else {
        out.push((lo, hi));
    }
}

fn max_distance(points: &[ScanPoint], line: &Line) -> f64 {
    points.iter().map(|p| line.signed_distance(&p.xy).abs()).fold(0.0, f64::max)
}

/// Lines of an ordered scan (consecutive beams). A full circle is cut at its widest gap first, so a
/// wall seen across the scan's start is one line.
pub fn extract_lines(points: &[ScanPoint], params: &LineParams) -> Vec<Line> {
    if points.len() < params.min_line_points.max(2) {
        return vec![];
    }
    // Rotate the ring so that it starts after its widest spatial gap.
    let n = points.len();
    let widest = (0..n).max_by(|&i, &j| {
        let gi = (points[(i + 1) % n].xy - points[i].xy).norm();
        let gj = (points[(j + 1) % n].xy - points[j].xy).norm();
        gi.total_cmp(&gj)
    });
    let start = widest.map(|i| (i + 1) % n).unwrap_or(0);
    let ring: Vec<ScanPoint> = (0..n).map(|k| points[(start + k) % n]).collect();
    // Clusters separated by gaps wider than max_line_gap.
    let mut clusters = Vec::new();
    let mut lo = 0;
    for i in 1..=n {
        if i == n || (ring[i].xy - ring[i - 1].xy).norm() > params.max_line_gap_m {
            clusters.push((lo, i));
            lo = i;
        }
    }
    let mut segments = Vec::new();
    for (lo, hi) in clusters {
        let mut parts = Vec::new();
        split(&ring, lo, hi, params, &mut parts);
        // Merge neighbours whose joint fit is still straight.
        let mut merged: Vec<(usize, usize)> = Vec::new();
        for (a, b) in parts {
            if let Some(last) = merged.last_mut() {
                let joint = (last.0, b);
                if let Some(l) = fit_line(&ring[joint.0..joint.1], params)
                    && max_distance(&ring[joint.0..joint.1], &l) <= params.min_split_dist_m
                {
                    *last = joint;
                    continue;
                }
            }
            merged.push((a, b));
        }
        segments.extend(merged);
    }
    let mut lines = Vec::new();
    for (lo, hi) in segments {
        let pts = &ring[lo..hi];
        if pts.len() < params.min_line_points {
            continue;
        }
        let Some(first) = fit_line(pts, params) else { continue };
        let inliers: Vec<ScanPoint> =
            pts.iter().copied().filter(|p| first.signed_distance(&p.xy).abs() <= params.outlier_dist_m).collect();
        let line = if inliers.len() < pts.len() { fit_line(&inliers, params) } else { Some(first) };
        if let Some(line) = line
            && line.points >= params.min_line_points
            && line.length_m() >= params.min_line_length_m
        {
            lines.push(line);
        }
    }
    lines
}

#[cfg(test)]
pub(crate) mod synthetic {
    use super::*;

    /// A deterministic generator of a scan from the origin against segments, with range noise and
    /// dropped beams (xorshift, no external crates).
    pub struct Scene {
        pub segments: Vec<(Vector2<f64>, Vector2<f64>)>,
        pub beams: usize,
        pub range_max_m: f64,
        pub noise_std_m: f64,
        pub dropout: f64,
        pub seed: u64,
    }

    impl Scene {
        pub fn new(segments: Vec<(Vector2<f64>, Vector2<f64>)>) -> Self {
            Scene { segments, beams: 360, range_max_m: 8.0, noise_std_m: 0.0, dropout: 0.0, seed: 7 }
        }

        pub fn scan(&self) -> Vec<ScanPoint> {
            let mut s = self.seed.max(1);
            let mut uniform = move || {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 11) as f64 / (1u64 << 53) as f64
            };
            let mut out = Vec::new();
            for i in 0..self.beams {
                let a = -std::f64::consts::PI + i as f64 * 2.0 * std::f64::consts::PI / self.beams as f64;
                let dir = Vector2::new(a.cos(), a.sin());
                let mut best = f64::INFINITY;
                for (p, q) in &self.segments {
                    // Solve t dir = p + u (q - p), 0 <= u <= 1, t > 0.
                    let e = q - p;
                    let det = dir.x * (-e.y) - dir.y * (-e.x);
                    if det.abs() < 1e-12 {
                        continue;
                    }
                    let t = (p.x * (-e.y) - p.y * (-e.x)) / det;
                    let u = (dir.x * p.y - dir.y * p.x) / det;
                    if t > 0.0 && (0.0..=1.0).contains(&u) {
                        best = best.min(t);
                    }
                }
                let (u1, u2, drop) = (uniform(), uniform(), uniform());
                if !best.is_finite() || best > self.range_max_m || drop < self.dropout {
                    continue;
                }
                let gauss = (-2.0 * u1.max(1e-300).ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
                let r = best + self.noise_std_m * gauss;
                out.push(ScanPoint { xy: dir * r, beam: dir, range_m: r, index: i });
            }
            out
        }
    }
}

#[cfg(test)]
mod tests {
    use super::synthetic::Scene;
    use super::*;

    fn v(x: f64, y: f64) -> Vector2<f64> {
        Vector2::new(x, y)
    }

    fn params() -> LineParams {
        LineParams::default()
    }

    #[test]
    fn one_wall_is_one_line_at_its_distance() {
        let mut scene = Scene::new(vec![(v(-1.0, 0.5), v(19.0, 0.5))]);
        scene.noise_std_m = 0.005;
        let lines = extract_lines(&scene.scan(), &params());
        assert_eq!(lines.len(), 1, "{lines:?}");
        let l = &lines[0];
        assert!((l.r_m - 0.5).abs() < 0.003, "{l:?}");
        assert!((l.alpha_rad - std::f64::consts::FRAC_PI_2).abs() < 0.01, "{l:?}");
        assert!(l.covariance[(0, 0)] > 0.0 && l.covariance[(0, 0)].sqrt() < 0.003, "{:?}", l.covariance);
        // Beams 1 degree apart are more than max_line_gap apart on the wall beyond about 3.3 m ahead
        // (and behind): the line covers the wall near the robot, which is the part that matters.
        assert!(l.length_m() > 3.5, "{}", l.length_m());
    }

    #[test]
    fn a_corridor_gives_two_lines_and_a_turned_wall_its_angle() {
        let yaw = 10f64.to_radians();
        // The right wall turned by 10 degrees about (0, -0.5).
        let far = v(-0.5 * 0.0, -0.5) + v(yaw.cos(), yaw.sin()) * 8.0;
        let near = v(0.0, -0.5) - v(yaw.cos(), yaw.sin()) * 1.0;
        let mut scene = Scene::new(vec![(v(-1.0, 0.5), v(19.0, 0.5)), (near, far)]);
        scene.noise_std_m = 0.005;
        let lines = extract_lines(&scene.scan(), &params());
        assert_eq!(lines.len(), 2, "{lines:?}");
        let right = lines.iter().find(|l| l.alpha_rad < 0.0).unwrap();
        // Its normal from the origin points to -y, turned by the wall's yaw.
        let want = -std::f64::consts::FRAC_PI_2 + yaw;
        assert!((right.alpha_rad - want).abs() < 1f64.to_radians() * 0.3, "{right:?}");
        assert!((right.r_m - 0.5 * yaw.cos()).abs() < 0.005, "{right:?}");
    }

    #[test]
    fn a_corner_splits_into_two_lines() {
        let scene = Scene::new(vec![(v(-2.0, 1.0), v(2.0, 1.0)), (v(2.0, 1.0), v(2.0, -2.0))]);
        let lines = extract_lines(&scene.scan(), &params());
        assert_eq!(lines.len(), 2, "{lines:?}");
        let mut alphas: Vec<f64> = lines.iter().map(|l| l.alpha_rad).collect();
        alphas.sort_by(f64::total_cmp);
        assert!(alphas[0].abs() < 0.02 && (alphas[1] - std::f64::consts::FRAC_PI_2).abs() < 0.02, "{alphas:?}");
    }

    #[test]
    fn a_short_wall_is_dropped_and_a_long_one_kept() {
        // 0.3 m long at 1 m: under min_line_length (and few points).
        let short = Scene::new(vec![(v(1.0, -0.15), v(1.0, 0.15))]);
        assert!(extract_lines(&short.scan(), &params()).is_empty());
        let long = Scene::new(vec![(v(1.0, -0.8), v(1.0, 0.8))]);
        assert_eq!(extract_lines(&long.scan(), &params()).len(), 1);
    }

    #[test]
    fn gaps_and_dropped_beams_keep_one_line_per_wall() {
        let mut scene = Scene::new(vec![(v(-1.0, 0.5), v(3.0, 0.5)), (v(3.2, 0.5), v(12.0, 0.5))]);
        scene.dropout = 0.1;
        scene.noise_std_m = 0.005;
        let lines = extract_lines(&scene.scan(), &params());
        assert_eq!(lines.len(), 1, "a 0.2 m gap is below max_line_gap: {lines:?}");
        let mut wide = Scene::new(vec![(v(-3.0, 0.5), v(-0.3, 0.5)), (v(0.6, 0.5), v(4.0, 0.5))]);
        wide.noise_std_m = 0.005;
        let lines = extract_lines(&wide.scan(), &params());
        assert_eq!(lines.len(), 2, "a 0.9 m gap splits the wall: {lines:?}");
    }

    #[test]
    fn no_wall_no_line() {
        assert!(extract_lines(&Scene::new(vec![]).scan(), &params()).is_empty());
        assert!(extract_lines(&[], &params()).is_empty());
    }

    #[test]
    fn outliers_are_dropped_before_the_final_fit() {
        let mut pts = Scene::new(vec![(v(-1.0, 0.5), v(6.0, 0.5))]).scan();
        let mid = pts.len() / 2;
        pts[mid].xy.y += 0.04; // within the split distance, beyond nothing: kept, but weighted
        pts[mid + 1].xy.y += 0.3; // a spike: split out or dropped as an outlier
        let lines = extract_lines(&pts, &params());
        assert!(!lines.is_empty());
        let best = lines.iter().max_by_key(|l| l.points).unwrap();
        assert!((best.r_m - 0.5).abs() < 0.002, "{best:?}");
    }
}
