//! A camera's pose over the map plane from a plane-to-image homography and the photo's intrinsics.
//!
//! Ground points are (east, north, 0) metres in a local frame; the camera's axes are x to the image's
//! right, y down it and z along the optical axis. A pinhole camera maps the plane by
//! `K [r1 r2 t]`, so `K^-1 H^-1` is that matrix up to scale: its first two columns are the rotation's
//! first two columns, its third the translation. The camera centre `-R^T t` gives the position (the
//! ground point below it) and the height; the image's top edge gives the heading.

/// A 3 x 3 matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];

/// A camera over the map plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// The ground point below the camera, east and north metres in the homography's ground frame.
    pub x_m: f64,
    pub y_m: f64,
    /// The camera's height above the map plane, metres.
    pub height_m: f64,
    /// Degrees clockwise from north to the image's top edge, in [0, 360).
    pub heading_deg: f64,
    /// The optical axis' angle from straight down, degrees.
    pub tilt_deg: f64,
}

/// Why a homography is not the view of a plane by a pinhole camera with these intrinsics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PoseProblem {
    /// Not invertible, or not finite.
    Singular,
    /// The rotation's first two columns differ in length or are far from perpendicular: a shear no
    /// pinhole view of a plane makes (`ratio` of their lengths, `cos` of their angle).
    Shear { ratio: f64, cos: f64 },
    /// The camera would look up at the plane from below, or see it mirrored.
    Mirror,
}

impl std::fmt::Display for PoseProblem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PoseProblem::Singular => write!(f, "the fit is singular"),
            PoseProblem::Shear { ratio, cos } => write!(
                f,
                "the fit shears the photo (axis lengths {ratio:.2} to 1, {:.0} degrees apart), which no camera over flat ground does",
                cos.clamp(-1.0, 1.0).acos().to_degrees()
            ),
            PoseProblem::Mirror => write!(f, "the fit mirrors the photo"),
        }
    }
}

/// The largest difference of the rotation's first two column lengths, and the largest cosine between
/// them, that a pose accepts: a true view of flat ground has 1 and 0 up to noise.
const MAX_SHEAR_RATIO: f64 = 1.25;
const MAX_SHEAR_COS: f64 = 0.2;

/// The pose of a camera whose `photo_to_ground` homography maps photo pixels (continuous coordinates,
/// the top-left corner at 0, 0) to ground metres, with focal length `focal_px` and principal point
/// (`cx`, `cy`) in the same pixels.
pub fn from_homography(photo_to_ground: &Mat3, focal_px: f64, cx: f64, cy: f64) -> Result<Pose, PoseProblem> {
    let g = inverse(photo_to_ground).ok_or(PoseProblem::Singular)?;
    let k_inv = [
        [1.0 / focal_px, 0.0, -cx / focal_px],
        [0.0, 1.0 / focal_px, -cy / focal_px],
        [0.0, 0.0, 1.0],
    ];
    let m = mul(&k_inv, &g);
    let col = |j: usize| [m[0][j], m[1][j], m[2][j]];
    let (m1, m2, m3) = (col(0), col(1), col(2));
    let (n1, n2) = (norm(m1), norm(m2));
    if !(n1 > 0.0 && n2 > 0.0 && n1.is_finite() && n2.is_finite()) {
        return Err(PoseProblem::Singular);
    }
    let ratio = n1.max(n2) / n1.min(n2);
    let cos = dot(m1, m2) / (n1 * n2);
    if ratio > MAX_SHEAR_RATIO || cos.abs() > MAX_SHEAR_COS {
        return Err(PoseProblem::Shear { ratio, cos });
    }
    let scale = 2.0 / (n1 + n2);
    for sign in [1.0, -1.0] {
        let s = sign * scale;
        let (r1, r2, t) = (m1.map(|v| v * s), m2.map(|v| v * s), m3.map(|v| v * s));
        let r3 = cross(r1, r2);
        let r = orthonormal([[r1[0], r2[0], r3[0]], [r1[1], r2[1], r3[1]], [r1[2], r2[2], r3[2]]]);
        // The camera centre -R^T t.
        let c: [f64; 3] = std::array::from_fn(|i| -(r[0][i] * t[0] + r[1][i] * t[1] + r[2][i] * t[2]));
        if c[2] <= 0.0 {
            continue;
        }
        // The rows of R are the camera's axes in the ground frame: z must point down at the plane.
        let optical = r[2];
        if optical[2] >= 0.0 {
            return Err(PoseProblem::Mirror);
        }
        let up_edge = [-r[1][0], -r[1][1]];
        let heading = up_edge[0].atan2(up_edge[1]).to_degrees().rem_euclid(360.0);
        return Ok(Pose {
            x_m: c[0],
            y_m: c[1],
            height_m: c[2],
            heading_deg: heading,
            tilt_deg: (-optical[2]).clamp(-1.0, 1.0).acos().to_degrees(),
        });
    }
    Err(PoseProblem::Mirror)
}

/// The nearest rotation to `a` (whose determinant is positive): its polar factor, by the iteration
/// R <- (R + R^-T) / 2, which converges quadratically from a near-rotation.
fn orthonormal(mut a: Mat3) -> Mat3 {
    for _ in 0..20 {
        let Some(inv) = inverse(&a) else { break };
        let next: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| (a[i][j] + inv[j][i]) / 2.0));
        let change: f64 = (0..3)
            .flat_map(|i| (0..3).map(move |j| (i, j)))
            .map(|(i, j)| (next[i][j] - a[i][j]).abs())
            .sum();
        a = next;
        if change < 1e-12 {
            break;
        }
    }
    a
}

/// `a` times `b`.
pub fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

/// The inverse of `a`, if it has one.
pub fn inverse(a: &Mat3) -> Option<Mat3> {
    let c = |i: usize, j: usize| {
        let (i1, i2) = ((i + 1) % 3, (i + 2) % 3);
        let (j1, j2) = ((j + 1) % 3, (j + 2) % 3);
        a[i1][j1] * a[i2][j2] - a[i1][j2] * a[i2][j1]
    };
    let det = a[0][0] * c(0, 0) + a[0][1] * c(0, 1) + a[0][2] * c(0, 2);
    if !det.is_finite() || det.abs() < 1e-300 {
        return None;
    }
    Some(std::array::from_fn(|i| std::array::from_fn(|j| c(j, i) / det)))
}

/// Where `h` maps the point (`x`, `y`); None at infinity.
pub fn apply(h: &Mat3, x: f64, y: f64) -> Option<(f64, f64)> {
    let w = h[2][0] * x + h[2][1] * y + h[2][2];
    if w.abs() < 1e-12 {
        return None;
    }
    Some((
        (h[0][0] * x + h[0][1] * y + h[0][2]) / w,
        (h[1][0] * x + h[1][1] * y + h[1][2]) / w,
    ))
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The photo-to-ground homography of a camera at `[x, y, h, heading, pitch, roll]` (pitch toward the
    /// top edge, roll toward the right edge) with intrinsics `(f, cx, cy)`, built from its rotation.
    fn camera_homography([x, y, h, heading, pitch, roll]: [f64; 6], (f, cx, cy): (f64, f64, f64)) -> Mat3 {
        let (b, p, r) = (heading.to_radians(), pitch.to_radians(), roll.to_radians());
        // Nadir axes in the ground frame: right along bearing b + 90, down along b + 180, z down.
        let right = [b.cos(), -b.sin(), 0.0];
        let down = [-b.sin(), -b.cos(), 0.0];
        let z = [0.0, 0.0, -1.0];
        // Pitch turns z toward -y (the top edge), then roll turns it toward +x.
        let (pc, ps, rc, rs) = (p.cos(), p.sin(), r.cos(), r.sin());
        let y_axis: [f64; 3] = std::array::from_fn(|k| down[k] * pc + z[k] * ps);
        let z1: [f64; 3] = std::array::from_fn(|k| -down[k] * ps + z[k] * pc);
        let x_axis: [f64; 3] = std::array::from_fn(|k| right[k] * rc - z1[k] * rs);
        let z_axis: [f64; 3] = std::array::from_fn(|k| right[k] * rs + z1[k] * rc);
        let rcw = [x_axis, y_axis, z_axis];
        let c = [x, y, h];
        let t: [f64; 3] = std::array::from_fn(|i| -dot(rcw[i], c));
        let k = [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]];
        let p3 = [
            [rcw[0][0], rcw[0][1], t[0]],
            [rcw[1][0], rcw[1][1], t[1]],
            [rcw[2][0], rcw[2][1], t[2]],
        ];
        inverse(&mul(&k, &p3)).unwrap()
    }

    #[test]
    fn recovers_position_height_heading_and_tilt() {
        for &(heading, pitch, roll) in &[
            (0.0, 0.0, 0.0),
            (37.0, 8.0, -4.0),
            (250.0, -10.0, 6.0),
            (359.0, 3.0, 0.0),
        ] {
            let h = camera_homography([120.0, -40.0, 300.0, heading, pitch, roll], (571.4, 200.0, 150.0));
            let pose = from_homography(&h, 571.4, 200.0, 150.0).unwrap();
            assert!(
                (pose.x_m - 120.0).abs() < 1e-6 && (pose.y_m + 40.0).abs() < 1e-6,
                "{pose:?}"
            );
            assert!((pose.height_m - 300.0).abs() < 1e-6, "{pose:?}");
            let dh = (pose.heading_deg - heading + 540.0).rem_euclid(360.0) - 180.0;
            assert!(dh.abs() < 1e-6, "heading {heading}: {pose:?}");
            let tilt = (pitch.to_radians().cos() * roll.to_radians().cos()).acos().to_degrees();
            assert!((pose.tilt_deg - tilt).abs() < 1e-6, "{pose:?}");
        }
    }

    #[test]
    fn scale_of_the_homography_does_not_matter() {
        let h = camera_homography([5.0, 7.0, 150.0, 90.0, 0.0, 0.0], (400.0, 200.0, 150.0));
        let h2: Mat3 = h.map(|r| r.map(|v| v * -3.5));
        let (a, b) = (
            from_homography(&h, 400.0, 200.0, 150.0).unwrap(),
            from_homography(&h2, 400.0, 200.0, 150.0).unwrap(),
        );
        assert!((a.x_m - b.x_m).abs() < 1e-9 && (a.height_m - b.height_m).abs() < 1e-9);
    }

    #[test]
    fn refuses_shear_mirror_and_singular_fits() {
        let mut sheared = camera_homography([0.0, 0.0, 200.0, 0.0, 0.0, 0.0], (400.0, 200.0, 150.0));
        sheared[0][1] += 0.3 * sheared[0][0];
        assert!(matches!(
            from_homography(&sheared, 400.0, 200.0, 150.0),
            Err(PoseProblem::Shear { .. })
        ));
        // The photo flipped left to right about its principal point.
        let h = camera_homography([0.0, 0.0, 200.0, 30.0, 2.0, 0.0], (400.0, 200.0, 150.0));
        let mirrored = mul(&h, &[[-1.0, 0.0, 400.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        assert_eq!(
            from_homography(&mirrored, 400.0, 200.0, 150.0),
            Err(PoseProblem::Mirror)
        );
        assert_eq!(
            from_homography(&[[0.0; 3]; 3], 400.0, 200.0, 150.0),
            Err(PoseProblem::Singular)
        );
    }
}
