//! `eval --index`: the place index kinds compared side by side, each trained in memory where the database lacks it.

use super::*;

/// The place index a searcher scans, as a report names it.
pub(super) fn index_label(searcher: &Searcher) -> String {
    match searcher.index() {
        None => "exact".into(),
        Some(ix) => {
            let e = &ix.entry;
            let lists = if e.lists > 1 {
                let p = searcher.index_params;
                let probes = if p.probes == 0 {
                    crate::search::IndexParams::default_probes(e.lists)
                } else {
                    p.probes.min(e.lists)
                };
                format!(", {probes} of {} lists", e.lists)
            } else {
                String::new()
            };
            format!(
                "{} {} B{lists}, {} re-ranked",
                e.kind, e.bytes_per_tile, searcher.index_params.rerank
            )
        }
    }
}

/// The modes of every index kind asked for beside the database's own: each kind searched by its own
/// modes (names marked with the kind), the database's index restored after.
pub(super) fn search_other_indexes(
    e: &Encoded,
    (searcher, opts): (&Searcher, &EvalOptions),
    truth: &Truth,
    outcomes: &mut [QueryOutcome],
) -> Result<Vec<ModeReport>, EvalError> {
    use crate::quantise::{IndexKind, IndexSpec};
    let own = searcher.index();
    let own_kind = own.as_ref().map_or(IndexKind::Exact, |i| i.kind());
    let mut out = Vec::new();
    for &kind in opts.index_kinds.iter().filter(|&&k| k != own_kind) {
        let index = match kind {
            IndexKind::Exact => None,
            kind => {
                let tiles = searcher.manifest.tiles();
                let base = own.as_ref().map(|i| IndexSpec {
                    kind,
                    bytes_per_tile: i.entry.bytes_per_tile,
                    lists: if i.entry.lists > 1 {
                        i.entry.lists
                    } else {
                        IndexSpec::lists_for(tiles)
                    },
                    seed: i.entry.seed,
                });
                let spec = IndexSpec {
                    kind,
                    ..opts.index_spec.or(base).unwrap_or(IndexSpec {
                        kind,
                        bytes_per_tile: IndexSpec::DEFAULT_BYTES_PER_TILE,
                        lists: IndexSpec::lists_for(tiles),
                        seed: 0,
                    })
                };
                let levels = searcher.levels_with_shards()?;
                let dims = searcher.manifest.encoder.place_dims;
                let ix = crate::search::CompactIndex::in_memory(spec, levels, dims).map_err(|err| {
                    FileError::new(
                        &searcher.db.join(MANIFEST),
                        format!("a {kind} index for the evaluation: {err}"),
                    )
                })?;
                Some(std::sync::Arc::new(ix))
            }
        };
        searcher.set_index(index);
        let label = format!(" [{kind}]");
        let r = search_every_mode(e, (searcher, opts), truth, outcomes, &label);
        searcher.set_index(own.clone());
        out.extend(r?);
    }
    Ok(out)
}
