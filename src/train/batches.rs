//! The batches of a step: P places x K views for the place branch, an equal share per level for the
//! height branch, drawn from the step's own generator.

use super::trainee::ViewSet;
use super::views::Place;
use crate::levels::Level;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

/// Up to `p` places in random order, no two closer than max(200 m, the larger of their tile sides).
fn spaced_places(places: &[Place], levels: &[Level], p: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let mut order: Vec<usize> = (0..places.len()).collect();
    order.shuffle(rng);
    let mut picked: Vec<usize> = Vec::new();
    for i in order {
        if picked.len() == p {
            break;
        }
        let a = &places[i];
        let ok = picked.iter().all(|&j| {
            let b = &places[j];
            let min = 200f64
                .max(levels[a.level].footprint_m.0)
                .max(levels[b.level].footprint_m.0);
            (a.x.0 - b.x.0).hypot(a.y.0 - b.y.0) >= min
        });
        if ok {
            picked.push(i);
        }
    }
    picked
}

/// P places x K views.
#[derive(Debug, Clone, Copy)]
pub(super) struct BatchShape {
    pub(super) places: usize,
    pub(super) views: usize,
}

/// The place batch of a step: its views and their labels (the place).
pub(super) fn place_batch(
    set: &ViewSet,
    levels: &[Level],
    shape: BatchShape,
    rng: &mut ChaCha8Rng,
) -> (Vec<usize>, Vec<u64>) {
    let picked = spaced_places(&set.places, levels, shape.places, rng);
    let mut views = Vec::new();
    let mut labels = Vec::new();
    for &p in &picked {
        let mut photos: Vec<usize> = (1..set.per_place).collect();
        photos.shuffle(rng);
        views.push(set.view(p, 0));
        for &v in photos.iter().take(shape.views - 1) {
            views.push(set.view(p, v));
        }
        labels.resize(views.len(), p as u64);
    }
    (views, labels)
}

/// The height batch of a step: about P x K views, an equal share per level, each from another place,
/// labelled with their level.
pub(super) fn height_batch(set: &ViewSet, shape: BatchShape, rng: &mut ChaCha8Rng) -> (Vec<usize>, Vec<u64>) {
    let mut by_level: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (i, p) in set.places.iter().enumerate() {
        by_level.entry(p.level).or_default().push(i);
    }
    let mut levels: Vec<usize> = by_level.keys().copied().filter(|l| by_level[l].len() >= 2).collect();
    levels.shuffle(rng);
    levels.truncate(shape.places);
    let per = (shape.places * shape.views / levels.len().max(1)).max(2);
    let mut views = Vec::new();
    let mut labels = Vec::new();
    for l in levels {
        let mut places = by_level[&l].clone();
        places.shuffle(rng);
        for &p in places.iter().take(per) {
            views.push(set.view(p, rng.random_range(0..set.per_place)));
            labels.push(l as u64);
        }
    }
    (views, labels)
}

/// The step's generator: the same seed and step give the same batches and dropout masks.
pub(super) fn step_rng(seed: u64, step: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(step as u64 + 1);
    rng
}
