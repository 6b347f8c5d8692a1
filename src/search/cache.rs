//! The level cache: sub-databases (or any values of a known size, such as served map tiles) held in
//! memory under a byte budget, least recently used evicted first.

use std::collections::HashMap;
use std::hash::Hash;
use std::sync::{Arc, Mutex};

/// Counters of a cache since it was made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CacheStats {
    /// Descriptor bytes held now.
    pub resident_bytes: u64,
    /// The budget resident bytes are kept under (a single level larger than it is held alone).
    pub budget_bytes: u64,
    /// Descriptor bytes read from shards.
    pub loaded_bytes: u64,
    pub hits: u64,
    pub misses: u64,
    pub evictions: u64,
    /// Levels held now.
    pub levels: usize,
}

struct Entry<T> {
    value: Arc<T>,
    bytes: u64,
    last_use: u64,
}

struct State<K, T> {
    entries: HashMap<K, Entry<T>>,
    clock: u64,
    stats: CacheStats,
}

/// An LRU map from a key (a level index unless told) to a shared value of a known size. Loading happens outside the map's lock,
/// under a per-key lock, so concurrent lookups of one missing level load it once and others proceed.
pub struct LevelCache<T, K = usize> {
    state: Mutex<State<K, T>>,
    loading: Mutex<HashMap<K, Arc<Mutex<()>>>>,
}

impl<T, K: Hash + Eq + Clone> LevelCache<T, K> {
    pub fn new(budget_bytes: u64) -> LevelCache<T, K> {
        LevelCache {
            state: Mutex::new(State {
                entries: HashMap::new(),
                clock: 0,
                stats: CacheStats {
                    budget_bytes,
                    ..CacheStats::default()
                },
            }),
            loading: Mutex::new(HashMap::new()),
        }
    }

    fn lookup(&self, key: &K) -> Option<Arc<T>> {
        let mut s = self.state.lock().expect("cache lock");
        s.clock += 1;
        let now = s.clock;
        let hit = s.entries.get_mut(key).map(|e| {
            e.last_use = now;
            e.value.clone()
        });
        if hit.is_some() {
            s.stats.hits += 1;
        }
        hit
    }

    /// The value of `key` when it is held (a hit), else `None` without loading it.
    pub fn get(&self, key: &K) -> Option<Arc<T>> {
        self.lookup(key)
    }

    /// The value of `key`, loaded by `load` (returning the value and its size in bytes) when absent. The
    /// flag says whether this call loaded it.
    pub fn get_or_load<E>(&self, key: K, load: impl FnOnce() -> Result<(T, u64), E>) -> Result<(Arc<T>, bool), E> {
        if let Some(v) = self.lookup(&key) {
            return Ok((v, false));
        }
        let gate = self
            .loading
            .lock()
            .expect("cache lock")
            .entry(key.clone())
            .or_default()
            .clone();
        let _loading = gate.lock().expect("cache lock");
        if let Some(v) = self.lookup(&key) {
            return Ok((v, false));
        }
        // The gate is dropped once the value is in (or its load failed): the gates are the loads under way.
        let (value, bytes) = load().inspect_err(|_| {
            self.loading.lock().expect("cache lock").remove(&key);
        })?;
        let value = Arc::new(value);
        let mut s = self.state.lock().expect("cache lock");
        s.stats.misses += 1;
        s.stats.loaded_bytes += bytes;
        while s.stats.resident_bytes + bytes > s.stats.budget_bytes && !s.entries.is_empty() {
            let oldest = s
                .entries
                .iter()
                .min_by_key(|(_, e)| e.last_use)
                .map(|(k, _)| k.clone())
                .expect("non-empty");
            let e = s.entries.remove(&oldest).expect("present");
            s.stats.resident_bytes -= e.bytes;
            s.stats.evictions += 1;
        }
        s.clock += 1;
        let last_use = s.clock;
        s.entries.insert(
            key.clone(),
            Entry {
                value: value.clone(),
                bytes,
                last_use,
            },
        );
        s.stats.resident_bytes += bytes;
        s.stats.levels = s.entries.len();
        drop(s);
        self.loading.lock().expect("cache lock").remove(&key);
        Ok((value, true))
    }

    pub fn stats(&self) -> CacheStats {
        let s = self.state.lock().expect("cache lock");
        CacheStats {
            levels: s.entries.len(),
            ..s.stats
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(c: &LevelCache<usize>, key: usize, bytes: u64) -> bool {
        c.get_or_load::<()>(key, || Ok((key, bytes))).unwrap().1
    }

    #[test]
    fn evicts_the_least_recently_used_under_the_budget() {
        let c = LevelCache::new(300);
        assert!(load(&c, 1, 100));
        assert!(load(&c, 2, 100));
        assert!(load(&c, 3, 100));
        assert!(!load(&c, 1, 100), "1 is resident");
        // 2 is now the least recently used.
        assert!(load(&c, 4, 100));
        let s = c.stats();
        assert_eq!((s.resident_bytes, s.levels, s.evictions), (300, 3, 1));
        assert!(!load(&c, 1, 100) && !load(&c, 3, 100) && !load(&c, 4, 100));
        assert!(load(&c, 2, 100), "2 was evicted");
        let s = c.stats();
        assert_eq!((s.hits, s.misses, s.loaded_bytes), (4, 5, 500));
    }

    #[test]
    fn a_level_over_the_budget_is_held_alone() {
        let c = LevelCache::new(150);
        load(&c, 1, 100);
        load(&c, 2, 400);
        let s = c.stats();
        assert_eq!((s.resident_bytes, s.levels), (400, 1));
        load(&c, 3, 100);
        assert_eq!(c.stats().resident_bytes, 100);
    }

    #[test]
    fn concurrent_misses_load_once() {
        let c = Arc::new(LevelCache::new(1000));
        let loads = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let handles: Vec<_> = (0..8)
            .map(|_| {
                let (c, loads) = (c.clone(), loads.clone());
                std::thread::spawn(move || {
                    c.get_or_load::<()>(7, || {
                        loads.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                        std::thread::sleep(std::time::Duration::from_millis(50));
                        Ok((7, 10))
                    })
                    .unwrap()
                })
            })
            .collect();
        for h in handles {
            assert_eq!(*h.join().unwrap().0, 7);
        }
        assert_eq!(loads.load(std::sync::atomic::Ordering::SeqCst), 1);
    }
}
