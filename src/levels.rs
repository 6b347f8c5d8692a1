//! Height levels: the flight-height range cut at a fixed interval, each level a sub-database whose tiles
//! have the side of the camera footprint at the level's centre height.

use crate::camera::Camera;
use crate::units::Metres;
use serde::{Deserialize, Serialize};

/// The highest flight height hevpr plans levels for, reads from a manifest or takes as a query's label:
/// 100 km, the edge of space, far above any aircraft that photographs the ground to navigate.
pub const MAX_HEIGHT_M: Metres = Metres(100_000.0);

/// The widest tile side hevpr cuts: 1000 km, about the width over which one projected CRS maps the ground
/// without gross distortion (a UTM zone is 668 km wide at the equator).
pub const MAX_FOOTPRINT_M: Metres = Metres(1_000_000.0);

/// One height level: flights in [min, max) are served by tiles of side `footprint`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Level {
    /// Position of the level in the range, from 0 at the lowest.
    pub index: usize,
    /// Lowest height of the level, inclusive.
    pub min_m: Metres,
    /// Highest height of the level, exclusive.
    pub max_m: Metres,
    /// The level's centre height: its height label.
    pub centre_m: Metres,
    /// Side of the square tile footprint at the centre height.
    pub footprint_m: Metres,
}

impl Level {
    /// The label used in paths and tile ids: the centre height in whole metres.
    pub fn label(&self) -> u32 {
        self.centre_m.0.round() as u32
    }
}

/// The levels covering [min, max) at `interval`; the last one may end past `max` when the range is not a
/// whole number of intervals, so that every height in the range has a level.
///
/// # Units
/// Heights and interval in metres above ground.
pub fn plan_levels(camera: &Camera, min: Metres, max: Metres, interval: Metres) -> Vec<Level> {
    let count = ((max.0 - min.0) / interval.0 - 1e-9).ceil().max(0.0) as usize;
    (0..count)
        .map(|index| {
            let lo = min.0 + index as f64 * interval.0;
            let centre = Metres(lo + interval.0 / 2.0);
            Level {
                index,
                min_m: Metres(lo),
                max_m: Metres(lo + interval.0),
                centre_m: centre,
                footprint_m: camera.square_footprint(centre),
            }
        })
        .collect()
}

/// The level whose range holds `height`, if any.
pub fn level_of(levels: &[Level], height: Metres) -> Option<&Level> {
    levels.iter().find(|l| height >= l.min_m && height < l.max_m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::units::Pixels;

    #[test]
    fn levels_at_fifty_metres() {
        let cam = Camera::new(Pixels(4000.0), Pixels(3000.0), Pixels(3000.0));
        let levels = plan_levels(&cam, Metres(100.0), Metres(600.0), Metres(50.0));
        assert_eq!(levels.len(), 10);
        assert_eq!(levels[0].centre_m, Metres(125.0));
        assert_eq!(levels[0].footprint_m, Metres(125.0));
        assert_eq!(levels[9].min_m, Metres(550.0));
        assert_eq!(levels[9].max_m, Metres(600.0));
        assert_eq!(levels[9].centre_m, Metres(575.0));
        assert_eq!(levels[3].label(), 275);
        assert_eq!(level_of(&levels, Metres(149.9)).unwrap().index, 0);
        assert_eq!(level_of(&levels, Metres(150.0)).unwrap().index, 1);
        assert!(level_of(&levels, Metres(600.0)).is_none());
        assert!(level_of(&levels, Metres(99.0)).is_none());
    }

    #[test]
    fn partial_last_level() {
        let cam = Camera::new(Pixels(1000.0), Pixels(1000.0), Pixels(1000.0));
        let levels = plan_levels(&cam, Metres(200.0), Metres(320.0), Metres(50.0));
        assert_eq!(levels.len(), 3);
        assert_eq!(levels[2].centre_m, Metres(325.0));
        assert!(level_of(&levels, Metres(319.0)).is_some());
        assert!(plan_levels(&cam, Metres(200.0), Metres(200.0), Metres(50.0)).is_empty());
    }
}
