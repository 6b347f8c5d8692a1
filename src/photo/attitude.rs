//! A camera's attitude as one rotation, whatever convention recorded it: the camera's axes (x to the
//! image's right, y down the image, z along the optical axis) in the local level frame NED (x north,
//! y east, z down).

use crate::units::Degrees;
use glam::{DMat3, DVec3, EulerRot};
use serde::Serialize;

/// How a maker's yaw, pitch and roll turn into a rotation. Both are Euler angles of NED in the order
/// ZYX (yaw about down, then pitch, then roll); they differ in the body the angles turn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Convention {
    /// The body's x axis is the optical axis: pitch 0 looks at the horizon, -90 straight down (DJI's
    /// gimbal, Parrot Anafi, Skydio).
    CameraAxisForward,
    /// The body is a camera looking straight down with the image's top edge forward: pitch 0 is
    /// nadir (Pix4D's camera namespace, as OpenDroneMap reads it).
    NadirBody,
}

impl Convention {
    /// The pitch that looks straight down.
    pub fn nadir_pitch_deg(self) -> f64 {
        match self {
            Convention::CameraAxisForward => -90.0,
            Convention::NadirBody => 0.0,
        }
    }

    /// Camera axes in the body's axes.
    fn camera_in_body(self) -> DMat3 {
        match self {
            // Image right = body y, image down = body z, optical axis = body x.
            Convention::CameraAxisForward => DMat3::from_cols(DVec3::Y, DVec3::Z, DVec3::X),
            // Image right = body y, image down = -body x, optical axis = body z.
            Convention::NadirBody => DMat3::from_cols(DVec3::Y, -DVec3::X, DVec3::Z),
        }
    }
}

/// A camera's rotation: camera axes into NED.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attitude(pub DMat3);

impl Attitude {
    /// From a maker's yaw, pitch and roll (degrees) in `convention`.
    pub fn from_angles(yaw: Degrees, pitch: Degrees, roll: Degrees, convention: Convention) -> Attitude {
        let body = DMat3::from_euler(EulerRot::ZYX, yaw.to_radians(), pitch.to_radians(), roll.to_radians());
        Attitude(body * convention.camera_in_body())
    }

    /// A camera looking straight down with the image's top edge toward `heading` (clockwise from
    /// north).
    pub fn nadir(heading: Degrees) -> Attitude {
        let (s, c) = heading.to_radians().sin_cos();
        let right = DVec3::new(-s, c, 0.0);
        let down = DVec3::new(-c, -s, 0.0);
        Attitude(DMat3::from_cols(right, down, DVec3::Z))
    }

    /// The attitude of `hevpr synth-queries`' frame (see `render::Frame`): the image's top edge toward
    /// `yaw`, the optical axis tilted by `pitch` toward the top edge, then by `roll` toward the right
    /// edge.
    pub fn from_frame(yaw: Degrees, pitch: Degrees, roll: Degrees) -> Attitude {
        let tilt = DMat3::from_rotation_y(roll.to_radians()) * DMat3::from_rotation_x(pitch.to_radians());
        Attitude(Attitude::nadir(yaw).0 * tilt)
    }

    /// Yaw, pitch and roll in `convention` (degrees), as a maker would record this attitude.
    pub fn to_angles(&self, convention: Convention) -> (Degrees, Degrees, Degrees) {
        let body = self.0 * convention.camera_in_body().transpose();
        let (y, p, r) = body.to_euler(EulerRot::ZYX);
        (
            Degrees(y.to_degrees()),
            Degrees(p.to_degrees()),
            Degrees(r.to_degrees()),
        )
    }

    /// The optical axis' angle from straight down.
    pub fn tilt(&self) -> Degrees {
        Degrees(self.0.z_axis.z.clamp(-1.0, 1.0).acos().to_degrees())
    }

    /// The bearing (clockwise from north, in (-180, 180]) of the image's top edge seen from above:
    /// the ground direction of the image's up axis, or, when that points straight down, of its
    /// right axis less 90 degrees.
    pub fn heading(&self) -> Degrees {
        let up = -self.0.y_axis;
        if up.x.hypot(up.y) > 1e-9 {
            Degrees(up.y.atan2(up.x).to_degrees())
        } else {
            let r = self.0.x_axis;
            Degrees(r.y.atan2(r.x).to_degrees() - 90.0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Attitude, b: &Attitude) -> bool {
        a.0.abs_diff_eq(b.0, 1e-9)
    }

    #[test]
    fn dji_nadir_is_a_nadir_camera_facing_its_yaw() {
        for yaw in [0.0, 37.0, -120.0, 180.0] {
            let dji = Attitude::from_angles(
                Degrees(yaw),
                Degrees(-90.0),
                Degrees(0.0),
                Convention::CameraAxisForward,
            );
            assert!(close(&dji, &Attitude::nadir(Degrees(yaw))), "yaw {yaw}");
            let pix4d = Attitude::from_angles(Degrees(yaw), Degrees(0.0), Degrees(0.0), Convention::NadirBody);
            assert!(close(&pix4d, &Attitude::nadir(Degrees(yaw))), "yaw {yaw}");
            assert!(
                (dji.heading().0 - yaw)
                    .rem_euclid(360.0)
                    .min((yaw - dji.heading().0).rem_euclid(360.0))
                    < 1e-9
            );
            assert!(dji.tilt().0 < 1e-6);
        }
    }

    #[test]
    fn a_forward_pitch_tilts_toward_the_top_edge() {
        // DJI pitch -80: 10 degrees off nadir toward the yaw; the optical axis leans north-east.
        let a = Attitude::from_angles(
            Degrees(45.0),
            Degrees(-80.0),
            Degrees(0.0),
            Convention::CameraAxisForward,
        );
        assert!((a.tilt().0 - 10.0).abs() < 1e-9);
        assert!((a.heading().0 - 45.0).abs() < 1e-9);
        let axis = a.0.z_axis;
        assert!(axis.x > 0.0 && axis.y > 0.0 && (axis.x - axis.y).abs() < 1e-12);
        // The frame renderer's pitch is the same tilt.
        assert!(close(
            &a,
            &Attitude::from_frame(Degrees(45.0), Degrees(10.0), Degrees(0.0))
        ));
    }

    #[test]
    fn angles_round_trip_in_both_conventions() {
        let a = Attitude::from_frame(Degrees(-63.0), Degrees(8.0), Degrees(-12.0));
        for c in [Convention::CameraAxisForward, Convention::NadirBody] {
            let (y, p, r) = a.to_angles(c);
            assert!(close(&Attitude::from_angles(y, p, r, c), &a), "{c:?}");
        }
        let (_, p, _) = a.to_angles(Convention::CameraAxisForward);
        assert!(p.0 > -90.0 && p.0 < -70.0, "{p:?}");
        // The roll tilts the optical axis toward the image's right edge.
        let rolled = Attitude::from_frame(Degrees(0.0), Degrees(0.0), Degrees(10.0));
        assert!((rolled.tilt().0 - 10.0).abs() < 1e-9);
        assert!(rolled.0.z_axis.y > 0.0, "right of a north-up image is east");
    }
}
