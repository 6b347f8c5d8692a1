//! The asymmetric-distance scan: each code's score is a bias plus one table entry per subspace. The
//! table (subspaces x 256 f32, 256 KiB at 256 bytes per code) stays in L2, so the scan is bound by
//! gathers: AVX-512 gathers 16 entries per instruction, AVX2 8, chosen at run time; the scalar loop is
//! the reference and the path elsewhere.

use super::pq::CENTROIDS;
use rayon::prelude::*;

/// Codes scored per parallel task.
const CODES_PER_TASK: usize = 4096;

/// A kernel of the scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScanPath {
    Scalar,
    Avx2,
    Avx512,
}

impl ScanPath {
    /// The fastest path this CPU runs.
    pub fn best() -> ScanPath {
        ScanPath::available().into_iter().last().unwrap_or(ScanPath::Scalar)
    }

    /// Every path this CPU runs, slowest first.
    pub fn available() -> Vec<ScanPath> {
        let mut v = vec![ScanPath::Scalar];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                v.push(ScanPath::Avx2);
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                v.push(ScanPath::Avx512);
            }
        }
        v
    }
}

/// `out[i] = bias + sum over s of table[s * 256 + codes[i * m + s]]` for every code of `m` bytes,
/// by the best path, in parallel over blocks of codes.
pub fn scan(table: &[f32], codes: &[u8], m: usize, bias: f32, out: &mut [f32]) {
    scan_with(ScanPath::best(), table, codes, m, bias, out)
}

/// [`scan`] by a given path.
///
/// # Panics
/// When the table is not `m` x 256, `out` does not hold one score per code, or the path is not
/// available on this CPU.
pub fn scan_with(path: ScanPath, table: &[f32], codes: &[u8], m: usize, bias: f32, out: &mut [f32]) {
    assert_eq!(
        table.len(),
        m * CENTROIDS,
        "table of {} entries for {m} subspaces",
        table.len()
    );
    assert_eq!(
        codes.len(),
        out.len() * m,
        "{} code bytes for {} scores of {m}",
        codes.len(),
        out.len()
    );
    assert!(
        ScanPath::available().contains(&path),
        "{path:?} is not available on this CPU"
    );
    let run = |(c, o): (&[u8], &mut [f32])| match path {
        ScanPath::Scalar => scan_scalar(table, c, m, bias, o),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the path is available (asserted above), so the CPU has AVX2; the lengths are checked.
        ScanPath::Avx2 => unsafe { scan_avx2(table, c, m, bias, o) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as for AVX2, with AVX-512F.
        ScanPath::Avx512 => unsafe { scan_avx512(table, c, m, bias, o) },
        #[cfg(not(target_arch = "x86_64"))]
        _ => unreachable!("only the scalar path is available off x86-64"),
    };
    if out.len() > CODES_PER_TASK {
        codes
            .par_chunks(CODES_PER_TASK * m)
            .zip(out.par_chunks_mut(CODES_PER_TASK))
            .for_each(run);
    } else {
        run((codes, out));
    }
}

fn scan_scalar(table: &[f32], codes: &[u8], m: usize, bias: f32, out: &mut [f32]) {
    for (code, o) in codes.chunks_exact(m).zip(out.iter_mut()) {
        *o = bias
            + code
                .iter()
                .enumerate()
                .map(|(s, &c)| table[s * CENTROIDS + c as usize])
                .sum::<f32>();
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn scan_avx2(table: &[f32], codes: &[u8], m: usize, bias: f32, out: &mut [f32]) {
    use std::arch::x86_64::*;
    let lanes = _mm256_setr_epi32(0, 256, 512, 768, 1024, 1280, 1536, 1792);
    let full = m / 8 * 8;
    for (code, o) in codes.chunks_exact(m).zip(out.iter_mut()) {
        let mut acc = _mm256_setzero_ps();
        let mut s = 0;
        while s < full {
            // SAFETY: s + 8 <= m bytes of this code; the indices are s*256 + lane*256 + byte, below
            // (s + 8) * 256 <= m * 256 = the table's length.
            unsafe {
                let bytes = _mm_loadl_epi64(code.as_ptr().add(s) as *const __m128i);
                let idx = _mm256_add_epi32(_mm256_cvtepu8_epi32(bytes), lanes);
                let v = _mm256_i32gather_ps::<4>(table.as_ptr().add(s * CENTROIDS), idx);
                acc = _mm256_add_ps(acc, v);
            }
            s += 8;
        }
        let mut lanes_out = [0f32; 8];
        // SAFETY: 8 floats stored into 8.
        unsafe { _mm256_storeu_ps(lanes_out.as_mut_ptr(), acc) };
        let mut total: f32 = lanes_out.iter().sum();
        for (k, &c) in code.iter().enumerate().skip(full) {
            total += table[k * CENTROIDS + c as usize];
        }
        *o = bias + total;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn scan_avx512(table: &[f32], codes: &[u8], m: usize, bias: f32, out: &mut [f32]) {
    use std::arch::x86_64::*;
    let lanes = _mm512_setr_epi32(
        0, 256, 512, 768, 1024, 1280, 1536, 1792, 2048, 2304, 2560, 2816, 3072, 3328, 3584, 3840,
    );
    let full = m / 16 * 16;
    for (code, o) in codes.chunks_exact(m).zip(out.iter_mut()) {
        let mut acc = _mm512_setzero_ps();
        let mut s = 0;
        while s < full {
            // SAFETY: s + 16 <= m bytes of this code; the indices stay below (s + 16) * 256 <= the
            // table's length.
            unsafe {
                let bytes = _mm_loadu_si128(code.as_ptr().add(s) as *const __m128i);
                let idx = _mm512_add_epi32(_mm512_cvtepu8_epi32(bytes), lanes);
                let v = _mm512_i32gather_ps::<4>(idx, table.as_ptr().add(s * CENTROIDS));
                acc = _mm512_add_ps(acc, v);
            }
            s += 16;
        }
        let mut total = _mm512_reduce_add_ps(acc);
        for (k, &c) in code.iter().enumerate().skip(full) {
            total += table[k * CENTROIDS + c as usize];
        }
        *o = bias + total;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn every_path_equals_the_scalar_scan() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        // 37 subspaces: full AVX-512 and AVX2 blocks and a ragged tail; 5,000 codes: parallel blocks.
        for (m, n) in [(37, 5000), (16, 3), (8, 100), (3, 10)] {
            let table: Vec<f32> = (0..m * CENTROIDS).map(|_| rng.random_range(-1.0..1.0)).collect();
            let codes: Vec<u8> = (0..n * m).map(|_| rng.random()).collect();
            let mut want = vec![0f32; n];
            scan_scalar(&table, &codes, m, 0.5, &mut want);
            // The reference itself: one code summed by hand.
            let first: f32 = 0.5 + (0..m).map(|s| table[s * CENTROIDS + codes[s] as usize]).sum::<f32>();
            assert!((want[0] - first).abs() < 1e-5);
            for path in ScanPath::available() {
                let mut got = vec![0f32; n];
                scan_with(path, &table, &codes, m, 0.5, &mut got);
                for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert!((a - b).abs() < 1e-4, "{path:?} m {m} code {i}: {a} against {b}");
                }
            }
        }
    }
}
