//! The snapshot being served. A poll of `manifest.json` notices a new snapshot, opens it aside and swaps
//! it in; lookups hold an `Arc` of the one they started on, so they finish on it.

use crate::checksum::sha256_hex;
use crate::database::MANIFEST;
use crate::localise::Refiner;
use crate::search::Searcher;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, RwLock};

/// What a refresh did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refresh {
    Unchanged,
    /// Now serving this snapshot number.
    Switched(u64),
    /// The new manifest is not served; the old snapshot stays.
    Refused(String),
}

/// One snapshot as served: its searcher, the refiner of its map, and its map as web tiles.
#[derive(Clone)]
pub struct Served {
    pub searcher: Arc<Searcher>,
    pub refiner: Arc<Refiner>,
    pub map: Arc<super::map::ServedMap>,
}

impl Served {
    fn new(searcher: Searcher) -> Served {
        let refiner = Arc::new(Refiner::open(&searcher.db, &searcher.manifest));
        Served {
            searcher: Arc::new(searcher),
            refiner,
            map: Arc::default(),
        }
    }
}

pub struct Snapshots {
    db: PathBuf,
    budget_bytes: u64,
    encoder_sha256: String,
    /// The snapshot's searcher and its map, swapped together.
    current: RwLock<Served>,
    /// sha256 of the manifest text last considered, served or refused.
    seen: Mutex<String>,
}

impl Snapshots {
    /// Serves `searcher`, whose encoder is the one loaded (`encoder_sha256`).
    pub fn new(searcher: Searcher, budget_bytes: u64, encoder_sha256: String) -> Snapshots {
        let db = searcher.db.clone();
        let seen = std::fs::read(db.join(MANIFEST))
            .map(|b| sha256_hex(&b))
            .unwrap_or_default();
        Snapshots {
            db,
            budget_bytes,
            encoder_sha256,
            current: RwLock::new(Served::new(searcher)),
            seen: Mutex::new(seen),
        }
    }

    pub fn current(&self) -> Arc<Searcher> {
        self.current.read().expect("snapshot lock").searcher.clone()
    }

    /// The snapshot served now, with its refiner.
    pub fn served(&self) -> Served {
        self.current.read().expect("snapshot lock").clone()
    }

    /// Re-reads the manifest and switches to it when it changed and was built with the loaded encoder.
    pub fn refresh(&self) -> Refresh {
        let path = self.db.join(MANIFEST);
        let Ok(bytes) = std::fs::read(&path) else {
            return Refresh::Unchanged;
        };
        let sha = sha256_hex(&bytes);
        let mut seen = self.seen.lock().expect("snapshot lock");
        if *seen == sha {
            return Refresh::Unchanged;
        }
        *seen = sha;
        match Searcher::open_with_budget(&self.db, self.budget_bytes) {
            Err(e) => Refresh::Refused(e.to_string()),
            Ok(s) if s.manifest.encoder.weights_sha256 != self.encoder_sha256 => Refresh::Refused(format!(
                "{}: snapshot {} was built with encoder {}, not the loaded {}; restart the server with its weights",
                path.display(),
                s.manifest.snapshot,
                s.manifest.encoder.weights_sha256,
                self.encoder_sha256
            )),
            Ok(s) => {
                let n = s.manifest.snapshot;
                *self.current.write().expect("snapshot lock") = Served::new(s);
                Refresh::Switched(n)
            }
        }
    }
}
