//! The paper's metrics on per-query outcomes: place recall at metre thresholds, height recall and mean
//! error, memory usage, performance ratio, latency percentiles; and how often height priors hold the
//! true level.

/// Place recall@N for each N in `ns`: the share of queries that have a positive (some tile within
/// `threshold_m`) whose top N hits include a tile within `threshold_m`. `distances_m[q]` are query q's hit
/// distances, best hit first. Queries without a positive are left out (they are counted separately).
pub fn place_recall(distances_m: &[Vec<f64>], has_positive: &[bool], ns: &[usize], threshold_m: f64) -> Vec<f64> {
    let counted = has_positive.iter().filter(|&&p| p).count();
    ns.iter()
        .map(|&n| {
            let hits = distances_m
                .iter()
                .zip(has_positive)
                .filter(|(d, &p)| p && d.iter().take(n).any(|&d| d <= threshold_m))
                .count();
            ratio(hits, counted)
        })
        .collect()
}

/// Height recall@N: the share of queries with a known height whose top N height hits include a label
/// within `threshold_m` of it.
pub fn height_recall(labels_m: &[Vec<f64>], truth_m: &[Option<f64>], ns: &[usize], threshold_m: f64) -> Vec<f64> {
    let counted = truth_m.iter().filter(|t| t.is_some()).count();
    ns.iter()
        .map(|&n| {
            let hits = labels_m
                .iter()
                .zip(truth_m)
                .filter(|(l, t)| t.is_some_and(|t| l.iter().take(n).any(|&h| (h - t).abs() <= threshold_m)))
                .count();
            ratio(hits, counted)
        })
        .collect()
}

/// Mean |top-1 label - truth| over queries with a known height and at least one hit (None if none).
pub fn height_mean_abs_error(labels_m: &[Vec<f64>], truth_m: &[Option<f64>]) -> Option<f64> {
    let errs: Vec<f64> = labels_m
        .iter()
        .zip(truth_m)
        .filter_map(|(l, t)| Some((l.first()? - (*t)?).abs()))
        .collect();
    (!errs.is_empty()).then(|| errs.iter().sum::<f64>() / errs.len() as f64)
}

/// (R@1 + R@5 + R@10) of a mode over the same sum for full search; `recalls` are at N = 1, 5, 10 first.
pub fn performance_ratio(recalls: &[f64], full: &[f64]) -> Option<f64> {
    let (a, b): (f64, f64) = (recalls.iter().take(3).sum(), full.iter().take(3).sum());
    (b > 0.0).then(|| a / b)
}

/// The `p`-th percentile (0-100) by linear interpolation between closest ranks (numpy's default).
pub fn percentile(values: &[f64], p: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = p / 100.0 * (v.len() - 1) as f64;
    let (lo, hi) = (rank.floor() as usize, rank.ceil() as usize);
    Some(v[lo] + (v[hi] - v[lo]) * (rank - lo as f64))
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        a as f64 / b as f64
    }
}

/// How often the levels of answers with a height prior hold the query's true level, against the height
/// stage's own pick; `None` when no answer had a usable prior.
pub(super) fn prior_report(
    m: &crate::database::Manifest,
    answers: &[crate::search::Answer],
    outcomes: &[super::QueryOutcome],
) -> Option<super::PriorReport> {
    let levels = &m.levels;
    let (mut n, mut within, mut searched, mut own) = (0usize, 0usize, 0usize, 0usize);
    let mut tolerance_m = 0.0;
    for (a, o) in answers.iter().zip(outcomes) {
        let (Some(p), Some(h)) = (&a.prior, o.height_m) else {
            continue;
        };
        let Some(truth) = levels.iter().find(|l| h >= l.min_m && h < l.max_m).map(|l| l.index) else {
            continue;
        };
        if p.note.is_some() {
            continue;
        }
        tolerance_m = p.prior.tolerance_m;
        n += 1;
        within += p.levels.contains(&truth) as usize;
        searched += a.levels_searched.contains(&truth) as usize;
        own += p.height_stage_levels.contains(&truth) as usize;
    }
    let share = |k: usize| k as f64 / n as f64;
    (n > 0).then(|| super::PriorReport {
        tolerance_m,
        queries: n,
        true_level_in_prior: share(within),
        true_level_searched: share(searched),
        true_level_in_height_stage: share(own),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn place_recall_by_hand() {
        // Query 0: first hit right at 100 m; query 1: right only at rank 3 within 200 m; query 2: never
        // right; query 3: no positive in range, so left out.
        let d = vec![
            vec![40.0, 500.0, 900.0],
            vec![300.0, 250.0, 150.0],
            vec![800.0, 700.0, 600.0],
            vec![50.0, 50.0, 50.0],
        ];
        let pos = [true, true, true, false];
        assert_eq!(
            place_recall(&d, &pos, &[1, 2, 3], 100.0),
            vec![1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0]
        );
        assert_eq!(
            place_recall(&d, &pos, &[1, 2, 3], 200.0),
            vec![1.0 / 3.0, 1.0 / 3.0, 2.0 / 3.0]
        );
        assert_eq!(place_recall(&d, &[false; 4], &[1], 200.0), vec![0.0]);
        // A threshold is inclusive.
        assert_eq!(place_recall(&[vec![100.0]], &[true], &[1], 100.0), vec![1.0]);
    }

    #[test]
    fn height_metrics_by_hand() {
        let labels = vec![vec![125.0, 175.0], vec![325.0, 275.0], vec![575.0, 525.0], vec![125.0]];
        let truth = [Some(130.0), Some(260.0), Some(400.0), None];
        assert_eq!(
            height_recall(&labels, &truth, &[1, 2], 50.0),
            vec![1.0 / 3.0, 2.0 / 3.0]
        );
        assert_eq!(
            height_recall(&labels, &truth, &[1, 2], 100.0),
            vec![2.0 / 3.0, 2.0 / 3.0]
        );
        let mae = height_mean_abs_error(&labels, &truth).unwrap();
        assert!((mae - (5.0 + 65.0 + 175.0) / 3.0).abs() < 1e-12);
        assert_eq!(height_mean_abs_error(&labels, &[None; 4]), None);
    }

    #[test]
    fn ratio_and_percentiles() {
        let r = performance_ratio(&[0.5, 0.6, 0.7, 0.9], &[0.5, 0.8, 0.9, 1.0]).unwrap();
        assert!((r - 1.8 / 2.2).abs() < 1e-12, "R@20 is not in the sum: {r}");
        assert_eq!(performance_ratio(&[0.5], &[0.0]), None);
        let v = [4.0, 1.0, 3.0, 2.0, 5.0];
        assert_eq!(percentile(&v, 50.0), Some(3.0));
        assert_eq!(percentile(&v, 95.0), Some(4.8));
        assert_eq!(percentile(&[7.0], 95.0), Some(7.0));
        assert_eq!(percentile(&[], 50.0), None);
    }
}
