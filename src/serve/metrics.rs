//! The server's Prometheus metrics: requests by endpoint and status, latency per stage, bytes loaded and
//! searched, and the level cache.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabels {
    pub endpoint: String,
    pub status: u16,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct HeadingLabels {
    /// explicit, xmp, csv, estimated or none.
    pub source: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StageLabels {
    /// decode, queue, encode, height, place or total.
    pub stage: String,
}

type Buckets = fn() -> Histogram;

fn seconds() -> Histogram {
    // 0.5 ms to about 33 s.
    Histogram::new(exponential_buckets(0.0005, 2.0, 17))
}

pub struct Metrics {
    registry: Registry,
    pub requests: Family<RequestLabels, Counter>,
    pub stage_seconds: Family<StageLabels, Histogram, Buckets>,
    pub bytes_searched: Counter,
    pub bytes_loaded: Counter,
    pub batch_size: Histogram,
    pub cache_resident_bytes: Gauge,
    pub cache_budget_bytes: Gauge,
    pub cache_levels: Gauge,
    pub snapshot: Gauge,
    pub snapshot_switches: Counter,
    pub snapshot_refused: Counter,
    pub lookups_by_heading: Family<HeadingLabels, Counter>,
}

impl Metrics {
    pub fn new() -> Metrics {
        let mut registry = Registry::with_prefix("hevpr");
        let requests = Family::<RequestLabels, Counter>::default();
        registry.register(
            "http_requests",
            "HTTP requests by endpoint and status",
            requests.clone(),
        );
        let stage_seconds = Family::<StageLabels, Histogram, Buckets>::new_with_constructor(seconds as Buckets);
        registry.register(
            "locate_stage_seconds",
            "Time of each stage of /v1/locate (encode, height and place are per query in a batch)",
            stage_seconds.clone(),
        );
        let bytes_searched = Counter::default();
        registry.register(
            "bytes_searched",
            "Descriptor bytes scored in place stages",
            bytes_searched.clone(),
        );
        let bytes_loaded = Counter::default();
        registry.register(
            "bytes_loaded",
            "Descriptor bytes read from shards into the cache",
            bytes_loaded.clone(),
        );
        let batch_size = Histogram::new([1.0, 2.0, 4.0, 8.0, 16.0, 32.0]);
        registry.register("encoder_batch_size", "Queries encoded together", batch_size.clone());
        let gauge = |registry: &mut Registry, name: &str, help: &str| {
            let g = Gauge::default();
            registry.register(name, help, g.clone());
            g
        };
        let cache_resident_bytes = gauge(&mut registry, "cache_resident_bytes", "Descriptor bytes held in memory");
        let cache_budget_bytes = gauge(&mut registry, "cache_budget_bytes", "The level cache's memory budget");
        let cache_levels = gauge(&mut registry, "cache_levels", "Level matrices held in memory");
        let snapshot = gauge(&mut registry, "snapshot", "The snapshot number being served");
        let snapshot_switches = Counter::default();
        registry.register(
            "snapshot_switches",
            "Moves to a new snapshot",
            snapshot_switches.clone(),
        );
        let snapshot_refused = Counter::default();
        registry.register(
            "snapshot_refused",
            "New snapshots not served (built with another encoder, or unreadable)",
            snapshot_refused.clone(),
        );
        let lookups_by_heading = Family::<HeadingLabels, Counter>::default();
        registry.register(
            "lookups_by_heading",
            "Lookups by where their heading came from",
            lookups_by_heading.clone(),
        );
        Metrics {
            lookups_by_heading,
            registry,
            requests,
            stage_seconds,
            bytes_searched,
            bytes_loaded,
            batch_size,
            cache_resident_bytes,
            cache_budget_bytes,
            cache_levels,
            snapshot,
            snapshot_switches,
            snapshot_refused,
        }
    }

    pub fn observe_stage(&self, stage: &str, seconds: f64) {
        self.stage_seconds
            .get_or_create(&StageLabels { stage: stage.into() })
            .observe(seconds);
    }

    pub fn count_heading(&self, source: crate::heading::HeadingSource) {
        self.lookups_by_heading
            .get_or_create(&HeadingLabels {
                source: source.name().into(),
            })
            .inc();
    }

    pub fn count_request(&self, endpoint: &str, status: u16) {
        self.requests
            .get_or_create(&RequestLabels {
                endpoint: endpoint.into(),
                status,
            })
            .inc();
    }

    /// The exposition text.
    pub fn encode(&self) -> String {
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &self.registry).expect("writing to a String");
        out
    }
}
