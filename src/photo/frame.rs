//! The view of a photo that lines up with the database's tiles: seen straight down, through the
//! recipe's camera. A photo of another camera is cropped (or padded) to the ground area the recipe
//! camera's frame covers from the same height, so it matches the tiles of its own level; a photo whose
//! gimbal pitch and roll are known is warped to nadir with the homography K R K^-1 first.

use super::{Attitude, FocalGiven, PhotoCamera, PhotoMeta, Sourced};
use crate::camera::Camera;
use crate::encoder::preprocess::{bilinear, MEAN};
use crate::units::Degrees;
use glam::DVec3;
use image::Rgb32FImage;
use rayon::prelude::*;
use serde::Serialize;

/// The largest tilt off nadir a photo is warped from; past it the photo is refused.
/// benches/README.md ("Tilt") has the accuracy by tilt this was chosen from.
pub const MAX_TILT_DEG: f64 = 25.0;

/// The longest side a framed view is given; a photo that would need more (a narrow camera padded to
/// a wide recipe frame) is framed at a lower resolution.
const MAX_SIDE_PX: f64 = 4096.0;

/// How photos are read, whatever the database: what the lookup says of their camera, and how far their
/// metadata is trusted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhotoReading {
    /// A focal length given with the lookup, before anything the photo says.
    pub focal: Option<FocalGiven>,
    /// Photos tilted further than this are refused.
    pub max_tilt: Degrees,
    /// False: the metadata is not read at all, and the photo is taken as the recipe camera's, nadir
    /// (how hevpr read photos before it read their metadata).
    pub metadata: bool,
}

impl Default for PhotoReading {
    /// Metadata read, the default tilt limit, no focal length given.
    fn default() -> Self {
        PhotoReading {
            focal: None,
            max_tilt: Degrees(MAX_TILT_DEG),
            metadata: true,
        }
    }
}

/// How photos are framed: for the database's camera, read as `reading` says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameOptions {
    /// The database's camera, whose frame the tiles were cut for.
    pub recipe: Camera,
    pub reading: PhotoReading,
}

impl FrameOptions {
    /// Photos read as [`PhotoReading::default`] says.
    pub fn new(recipe: Camera) -> FrameOptions {
        FrameOptions {
            recipe,
            reading: PhotoReading::default(),
        }
    }
}

/// What was done to a photo before it was encoded, and why: every answer carries it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Framing {
    pub camera: PhotoCamera,
    /// The camera's tilt off nadir as recorded, degrees; absent when the photo records no pitch.
    pub tilt_deg: Option<f64>,
    /// The fields the tilt came from.
    pub tilt_source: Option<String>,
    /// What was done, in order: warped to nadir, cropped or padded to the recipe frame, or used as taken.
    pub actions: Vec<String>,
    /// Size of the view encoded, pixels.
    pub size_px: (u32, u32),
    /// Where the view's centre lies from the point below the camera, (east, north) per metre of
    /// height: zero unless a tilted photo's view looks down on the ground ahead. A tile found for the
    /// view is this far (times its height) from where the photo was taken.
    pub ground_ahead: [f64; 2],
    /// Metadata problems (fields left out) and assumptions made.
    pub notes: Vec<String>,
    /// The photo's own GPS position, to compare answers with.
    pub gps: Option<Sourced<super::GpsFix>>,
    /// When it was taken (EXIF DateTimeOriginal).
    pub time: Option<String>,
}

/// A photo framed for the encoder.
#[derive(Debug, Clone)]
pub struct Framed {
    /// The view the encoder gets.
    pub image: Rgb32FImage,
    /// For a warped photo, the photo framed for the recipe camera but not warped: what refinement
    /// matches, since it fits the camera's tilt itself.
    pub refine_image: Option<Rgb32FImage>,
    /// The heading of the view's top edge from the metadata.
    pub heading: Option<Sourced<Degrees>>,
    pub framing: Framing,
}

/// Why a photo cannot be framed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("{fields}: tilted {tilt:.1} degrees off straight down, past the limit of {max:.0} degrees")]
    TooTilted { tilt: f64, max: f64, fields: String },
}

/// Frames `image` (decoded; `meta` read from the same file) for a database of `opts.recipe`'s camera.
pub fn frame_photo(image: Rgb32FImage, meta: &PhotoMeta, opts: &FrameOptions) -> Result<Framed, FrameError> {
    let (w, h) = image.dimensions();
    let blank = PhotoMeta::of_size(w, h);
    let meta = if opts.reading.metadata { meta } else { &blank };
    let camera = PhotoCamera::of(meta, opts.reading.focal, &opts.recipe);
    let mut notes = meta.problems.clone();
    if !opts.reading.metadata {
        notes.push("metadata not read: taken as the recipe's camera, looking straight down".into());
    } else if camera.assumed {
        notes.push(format!("no focal length in the metadata: {}", camera.focal_source));
    }
    let attitude = meta.attitude().filter(|_| meta.tilt_known());
    let tilt = attitude.as_ref().map(|a| a.value.tilt().0);
    if let (Some(t), Some(a)) = (tilt, &attitude) {
        if t > opts.reading.max_tilt.0 {
            return Err(FrameError::TooTilted {
                tilt: t,
                max: opts.reading.max_tilt.0,
                fields: a.source.clone(),
            });
        }
    }
    let heading = meta.heading();
    let mut actions = Vec::new();
    let tilted = attitude.as_ref().filter(|a| a.value.tilt().0 >= 0.05);
    let mut ground_ahead = [0.0; 2];
    let (fo, size, size_px) = view_size(&camera, &opts.recipe, (w, h));
    let centred =
        (camera.principal_px.0 - w as f64 / 2.0).abs() < 0.01 && (camera.principal_px.1 - h as f64 / 2.0).abs() < 0.01;
    let level = Attitude::nadir(Degrees(0.0));
    let framed = if size_px == (w, h) && centred && (fo - camera.focal_px).abs() < 1e-9 {
        if tilted.is_none() {
            actions.push("used as taken: its frame is the recipe camera's".into());
        }
        None
    } else {
        if !camera.assumed && (size_px != (w, h) || !centred) {
            let (cw, ch) = (w as f64 * fo / camera.focal_px, h as f64 * fo / camera.focal_px);
            let fit = if size.0 <= cw + 0.5 && size.1 <= ch + 0.5 {
                "cropped"
            } else {
                "padded"
            };
            actions.push(format!(
                "{fit} to the ground the recipe camera's frame covers: {} x {} px of the {w} x {h} px photo",
                size_px.0, size_px.1
            ));
        }
        Some(warp(&image, &camera, &level, &View::level(fo, size_px), Fill::Mean))
    };
    // A tilted photo's view looks straight down on the ground its camera looked at, so it keeps what the
    // photo shows; refinement, which fits the tilt itself, gets the photo as framed but not warped.
    let (image, refine_image) = match tilted {
        Some(a) => {
            let ahead = a.value.tilt().to_radians().tan();
            actions.insert(
                0,
                format!(
                    "warped to straight down from {:.1} degrees of tilt ({}), centred on the ground its camera looked at, {ahead:.2} x the height ahead of the point below it",
                    a.value.tilt().0,
                    a.source
                ),
            );
            let view = View::looking_down(&a.value, fo, size_px);
            ground_ahead = [view.ground.y, view.ground.x];
            let warped = warp(&image, &camera, &a.value, &view, Fill::Edge);
            (warped, Some(framed.unwrap_or(image)))
        }
        None => (framed.unwrap_or(image), None),
    };
    Ok(Framed {
        image,
        refine_image,
        heading,
        framing: Framing {
            camera,
            tilt_deg: tilt,
            tilt_source: attitude.map(|a| a.source),
            actions,
            size_px,
            ground_ahead,
            notes,
            gps: meta.gps.clone(),
            time: meta.time.clone(),
        },
    })
}

/// The view's focal length and size (exact and in whole pixels): the recipe camera's frame at the photo's
/// scale, unless nothing says the photo's camera (then the photo's own size); at most MAX_SIDE_PX.
fn view_size(camera: &PhotoCamera, recipe: &Camera, (w, h): (u32, u32)) -> (f64, (f64, f64), (u32, u32)) {
    let (mut fo, mut size) = if camera.assumed {
        (camera.focal_px, (w as f64, h as f64))
    } else {
        let s = camera.focal_px / recipe.focal_px.0;
        (camera.focal_px, (recipe.width_px.0 * s, recipe.height_px.0 * s))
    };
    let longest = size.0.max(size.1);
    if longest > MAX_SIDE_PX {
        let k = MAX_SIDE_PX / longest;
        fo *= k;
        size = (size.0 * k, size.1 * k);
    }
    let size_px = ((size.0.round() as u32).max(1), (size.1.round() as u32).max(1));
    (fo, size, size_px)
}

/// The framed view: a camera looking straight down at `ground` (NED, in units of the photo camera's
/// height, from the photo camera), its image axes `right` and `down`, its focal length and size with
/// the principal point at its centre.
struct View {
    ground: DVec3,
    right: DVec3,
    down: DVec3,
    focal: f64,
    size: (u32, u32),
}

impl View {
    /// Straight down from the photo's own camera, the image axes the photo's (an untilted photo).
    fn level(focal: f64, size: (u32, u32)) -> View {
        let n = Attitude::nadir(Degrees(0.0)).0;
        View {
            ground: DVec3::Z,
            right: n.x_axis,
            down: n.y_axis,
            focal,
            size,
        }
    }

    /// Straight down on the ground point `a`'s optical axis meets, the top edge toward `a`'s heading.
    fn looking_down(a: &Attitude, focal: f64, size: (u32, u32)) -> View {
        let axis = a.0.z_axis;
        let n = Attitude::nadir(a.heading()).0;
        View {
            ground: axis / axis.z,
            right: n.x_axis,
            down: n.y_axis,
            focal,
            size,
        }
    }
}

/// What a view shows of the ground outside its photo.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fill {
    /// The ImageNet mean colour, which the encoder's normalisation makes zero: a narrower camera's frame
    /// padded out to the recipe camera's.
    Mean,
    /// The photo's nearest edge pixel: the near corners a tilted photo's view straight down leaves
    /// (measured: 5-6 points of R@1 over the mean colour on 15-degree photos; benches/README.md).
    Edge,
}

/// `view` as the photo `img` shows it, taken by `camera` at rotation `from`: each view pixel's ground
/// point (the plane below the camera) is projected into the photo (a plane-induced homography;
/// K_photo R_from^T K_view^-1 for a view below the camera) and sampled bilinearly; ground outside the
/// photo as `fill` says.
fn warp(img: &Rgb32FImage, camera: &PhotoCamera, from: &Attitude, view: &View, fill: Fill) -> Rgb32FImage {
    let (w, h) = (img.width() as f64, img.height() as f64);
    let back = from.0.transpose();
    let (vw, vh) = view.size;
    let (cx, cy) = (vw as f64 / 2.0, vh as f64 / 2.0);
    let (px, py) = camera.principal_px;
    let mut data = vec![0f32; vw as usize * vh as usize * 3];
    data.par_chunks_mut(vw as usize * 3).enumerate().for_each(|(v, row)| {
        for u in 0..vw as usize {
            let (a, b) = ((u as f64 + 0.5 - cx) / view.focal, (v as f64 + 0.5 - cy) / view.focal);
            let r = back * (view.ground + a * view.right + b * view.down);
            let rgb = if r.z > 1e-6 {
                let col = px + camera.focal_px * r.x / r.z;
                let rw = py + camera.focal_px * r.y / r.z;
                let inside = (0.0..=w).contains(&col) && (0.0..=h).contains(&rw);
                match (inside, fill) {
                    (true, _) => bilinear(img, col, rw),
                    (false, Fill::Edge) => bilinear(img, col.clamp(0.0, w), rw.clamp(0.0, h)),
                    (false, Fill::Mean) => MEAN,
                }
            } else {
                MEAN
            };
            row[u * 3..u * 3 + 3].copy_from_slice(&rgb);
        }
    });
    Rgb32FImage::from_raw(vw, vh, data).expect("a buffer of the view's size")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::photo::{Angles, Convention};
    use crate::units::Pixels;

    fn checker(w: u32, h: u32) -> Rgb32FImage {
        Rgb32FImage::from_fn(w, h, |x, y| {
            let v = if (x / 8 + y / 8) % 2 == 0 { 0.9 } else { 0.1 };
            image::Rgb([v, x as f32 / w as f32, y as f32 / h as f32])
        })
    }

    #[test]
    fn a_photo_of_the_recipe_camera_is_used_as_taken() {
        let recipe = Camera::new(Pixels(400.0), Pixels(300.0), Pixels(285.0));
        let img = checker(400, 300);
        let f = frame_photo(img.clone(), &PhotoMeta::of_size(400, 300), &FrameOptions::new(recipe)).unwrap();
        assert_eq!(f.image, img);
        assert!(f.framing.actions[0].starts_with("used as taken"));
        assert!(f.framing.notes[0].contains("no focal length"), "{:?}", f.framing.notes);
    }

    #[test]
    fn a_wider_camera_is_cropped_to_the_recipe_frame() {
        // Recipe 70 degrees wide; the photo's camera 50% wider (105 degrees), the same pixel count.
        let recipe = Camera::from_hfov(Pixels(400.0), Pixels(300.0), Degrees(70.0));
        let wide = Camera::from_hfov(Pixels(400.0), Pixels(300.0), Degrees(105.0));
        let img = checker(400, 300);
        let mut opts = FrameOptions::new(recipe);
        opts.reading.focal = Some(FocalGiven::Px(wide.focal_px));
        let f = frame_photo(img.clone(), &PhotoMeta::of_size(400, 300), &opts).unwrap();
        let s = wide.focal_px.0 / recipe.focal_px.0;
        assert_eq!(f.image.width(), (400.0 * s).round() as u32);
        assert!(f.framing.actions[0].starts_with("cropped"), "{:?}", f.framing.actions);
        // The centre pixel is the photo's centre pixel.
        let (cw, ch) = (f.image.width() / 2, f.image.height() / 2);
        let got = f.image.get_pixel(cw, ch).0;
        let want = img.get_pixel(200, 150).0;
        assert!(
            (got[1] - want[1]).abs() < 0.01 && (got[2] - want[2]).abs() < 0.01,
            "{got:?} {want:?}"
        );
    }

    #[test]
    fn a_tilt_is_warped_to_nadir_and_a_steep_one_refused() {
        let recipe = Camera::new(Pixels(400.0), Pixels(300.0), Pixels(300.0));
        let mut m = PhotoMeta::of_size(400, 300);
        m.camera = Some(Angles {
            yaw_deg: Some(30.0),
            pitch_deg: Some(-80.0),
            roll_deg: Some(0.0),
            convention: Convention::CameraAxisForward,
            source: "XMP drone-dji:Gimbal{Yaw,Pitch,Roll}Degree".into(),
        });
        let img = checker(400, 300);
        let f = frame_photo(img.clone(), &m, &FrameOptions::new(recipe)).unwrap();
        assert_eq!(f.image.dimensions(), (400, 300));
        assert!((f.framing.tilt_deg.unwrap() - 10.0).abs() < 1e-9);
        assert!(f.framing.actions[0].starts_with("warped"), "{:?}", f.framing.actions);
        assert!((f.heading.unwrap().value.0 - 30.0).abs() < 1e-9);
        // The view looks down on the ground the photo's centre shows; the point below the camera lies
        // behind it, where the photo (pitched toward its top edge) shows it below its centre.
        let row = |p: [f32; 3]| p[2] as f64 * 300.0;
        assert!((row(f.image.get_pixel(200, 150).0) - 150.0).abs() < 1.5);
        let below = 150.0 + 300.0 * 10f64.to_radians().tan();
        assert!((row(f.image.get_pixel(200, below as u32).0) - below).abs() < 1.5);
        // The near corners lie beyond the photo (its near edge spans less ground): they repeat its edge
        // pixel (green is the photo's column), not the mean colour.
        let corner = f.image.get_pixel(0, 299).0;
        assert!(corner != MEAN && corner[1] < 0.002, "{corner:?}");
        assert_eq!(
            f.refine_image.as_ref(),
            Some(&img),
            "refinement gets the photo unwarped"
        );
        // That ground lies tan(10 degrees) x the height ahead, toward the heading of 30 degrees.
        let [east, north] = f.framing.ground_ahead;
        let ahead = 10f64.to_radians().tan();
        assert!((east - ahead * 0.5).abs() < 1e-9 && (north - ahead * 0.75f64.sqrt()).abs() < 1e-9);
        m.camera.as_mut().unwrap().pitch_deg = Some(-60.0);
        let err = frame_photo(img, &m, &FrameOptions::new(recipe)).unwrap_err();
        assert!(
            err.to_string().contains("30.0 degrees") && err.to_string().contains("Gimbal{Yaw,Pitch,Roll}Degree"),
            "{err}"
        );
    }
}
