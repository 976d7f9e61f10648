//! Dot products and squared L2 distances with AVX-512 / AVX2+FMA picked at run time: the
//! crate is built for baseline x86-64 (SSE2), and FAISS's wheels dispatch to AVX2/AVX-512,
//! so without this the graph and inverted-file scans would start 2–4× behind.

/// `a · b`.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked just above), the kernel's one
            // precondition: it reads only within both slices.
            return unsafe { x86::dot_avx512(a, b) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above), the kernel's one
            // precondition: it reads only within both slices.
            return unsafe { x86::dot_avx2(a, b) };
        }
    }
    dot_portable(a, b)
}

/// `‖a − b‖²`.
#[inline]
pub fn l2sq(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked just above), the kernel's one
            // precondition: it reads only within both slices.
            return unsafe { x86::l2_avx512(a, b) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above), the kernel's one
            // precondition: it reads only within both slices.
            return unsafe { x86::l2_avx2(a, b) };
        }
    }
    l2_portable(a, b)
}

/// `[q · r₀, …, q · r₃]`: four rows at a time load each query chunk once and keep four
/// independent sums in flight (FAISS's `fvec_inner_product_batch_4`).
#[inline]
pub fn dot4(q: &[f32], r: [&[f32]; 4]) -> [f32; 4] {
    debug_assert!(r.iter().all(|x| x.len() == q.len()));
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU supports AVX-512F (checked just above), the kernel's one
        // precondition: it reads only within the five slices.
        return unsafe { x86::dot4_avx512(q, r) };
    }
    r.map(|x| dot(q, x))
}

/// `[‖q − r₀‖², …, ‖q − r₃‖²]`, as [`dot4`].
#[inline]
pub fn l2sq4(q: &[f32], r: [&[f32]; 4]) -> [f32; 4] {
    debug_assert!(r.iter().all(|x| x.len() == q.len()));
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU supports AVX-512F (checked just above), the kernel's one
        // precondition: it reads only within the five slices.
        return unsafe { x86::l2_4_avx512(q, r) };
    }
    r.map(|x| l2sq(q, x))
}

/// Eight independent accumulators let the compiler vectorise without reassociating.
fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

fn l2_portable(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| (x - y) * (x - y))
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            let d = x[i] - y[i];
            acc[i] += d * d;
        }
    }
    acc.iter().sum::<f32>() + tail
}

// Every kernel reads `a`, `b` (or `q`, `r`) only below `n`, the shortest length, so each is
// sound on any slices; the CPU feature it is compiled for is its one precondition.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// The mask of the first `k < 16` lanes.
    #[inline]
    fn first_lanes(k: usize) -> __mmask16 {
        debug_assert!(k < 16);
        ((1u32 << k) - 1) as __mmask16
    }

    macro_rules! kernel512 {
        ($name:ident, |$s:ident, $x:ident, $y:ident| $body:expr) => {
            /// # Safety
            /// The CPU must support AVX-512F.
            #[target_feature(enable = "avx512f")]
            pub unsafe fn $name(a: &[f32], b: &[f32]) -> f32 {
                let n = a.len().min(b.len());
                let (pa, pb) = (a.as_ptr(), b.as_ptr());
                let mut acc = [_mm512_setzero_ps(); 4];
                let mut i = 0;
                while i + 64 <= n {
                    for (j, s) in acc.iter_mut().enumerate() {
                        // SAFETY: j < 4 and i + 64 ≤ n, so the 16 floats at i + 16·j lie
                        // within both slices; `loadu` takes any alignment.
                        let ($x, $y) = unsafe {
                            (
                                _mm512_loadu_ps(pa.add(i + 16 * j)),
                                _mm512_loadu_ps(pb.add(i + 16 * j)),
                            )
                        };
                        let $s = *s;
                        *s = $body;
                    }
                    i += 64;
                }
                while i + 16 <= n {
                    // SAFETY: i + 16 ≤ n ≤ a.len(): the 16 floats at i lie within a.
                    let $x = unsafe { _mm512_loadu_ps(pa.add(i)) };
                    // SAFETY: i + 16 ≤ n ≤ b.len(), as for a.
                    let $y = unsafe { _mm512_loadu_ps(pb.add(i)) };
                    let $s = acc[0];
                    acc[0] = $body;
                    i += 16;
                }
                if i < n {
                    let mask = first_lanes(n - i);
                    // SAFETY: i < n, so `add(i)` stays within both slices, and the masked
                    // load reads only the n − i < 16 lanes of `mask`, all below n; masked-off
                    // lanes are not accessed (AVX-512 suppresses their faults).
                    let ($x, $y) = unsafe {
                        (
                            _mm512_maskz_loadu_ps(mask, pa.add(i)),
                            _mm512_maskz_loadu_ps(mask, pb.add(i)),
                        )
                    };
                    let $s = acc[1];
                    acc[1] = $body;
                }
                let s = _mm512_add_ps(_mm512_add_ps(acc[0], acc[1]), _mm512_add_ps(acc[2], acc[3]));
                _mm512_reduce_add_ps(s)
            }
        };
    }

    macro_rules! kernel512x4 {
        ($name:ident, |$s:ident, $x:ident, $y:ident| $body:expr) => {
            /// # Safety
            /// The CPU must support AVX-512F.
            #[target_feature(enable = "avx512f")]
            pub unsafe fn $name(q: &[f32], r: [&[f32]; 4]) -> [f32; 4] {
                let n = r.iter().fold(q.len(), |m, x| m.min(x.len()));
                let pq = q.as_ptr();
                let pr = r.map(|x| x.as_ptr());
                let mut acc = [_mm512_setzero_ps(); 4];
                let mut i = 0;
                while i + 16 <= n {
                    // SAFETY: i + 16 ≤ n ≤ q.len(): the 16 floats at i lie within q.
                    let $x = unsafe { _mm512_loadu_ps(pq.add(i)) };
                    for j in 0..4 {
                        // SAFETY: i + 16 ≤ n ≤ r[j].len(), as for q.
                        let $y = unsafe { _mm512_loadu_ps(pr[j].add(i)) };
                        let $s = acc[j];
                        acc[j] = $body;
                    }
                    i += 16;
                }
                if i < n {
                    let mask = first_lanes(n - i);
                    // SAFETY: i < n ≤ q.len(), and only the n − i lanes of `mask` are read
                    // (masked-off lanes are not accessed).
                    let $x = unsafe { _mm512_maskz_loadu_ps(mask, pq.add(i)) };
                    for j in 0..4 {
                        // SAFETY: i < n ≤ r[j].len(), the same masked read as for q.
                        let $y = unsafe { _mm512_maskz_loadu_ps(mask, pr[j].add(i)) };
                        let $s = acc[j];
                        acc[j] = $body;
                    }
                }
                acc.map(|a| _mm512_reduce_add_ps(a))
            }
        };
    }

    kernel512x4!(dot4_avx512, |s, x, y| _mm512_fmadd_ps(x, y, s));
    kernel512x4!(l2_4_avx512, |s, x, y| {
        let d = _mm512_sub_ps(x, y);
        _mm512_fmadd_ps(d, d, s)
    });

    kernel512!(dot_avx512, |s, x, y| _mm512_fmadd_ps(x, y, s));
    kernel512!(l2_avx512, |s, x, y| {
        let d = _mm512_sub_ps(x, y);
        _mm512_fmadd_ps(d, d, s)
    });

    /// The sum of the 8 lanes (register arithmetic only: safe within an AVX2 kernel).
    #[target_feature(enable = "avx2,fma")]
    fn hsum256(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    macro_rules! kernel256 {
        ($name:ident, |$s:ident, $x:ident, $y:ident| $body:expr, $scalar:expr) => {
            /// # Safety
            /// The CPU must support AVX2 and FMA.
            #[target_feature(enable = "avx2,fma")]
            pub unsafe fn $name(a: &[f32], b: &[f32]) -> f32 {
                let n = a.len().min(b.len());
                let (pa, pb) = (a.as_ptr(), b.as_ptr());
                let mut acc = [_mm256_setzero_ps(); 4];
                let mut i = 0;
                while i + 32 <= n {
                    for (j, s) in acc.iter_mut().enumerate() {
                        // SAFETY: j < 4 and i + 32 ≤ n, so the 8 floats at i + 8·j lie within
                        // both slices; `loadu` takes any alignment.
                        let ($x, $y) = unsafe {
                            (
                                _mm256_loadu_ps(pa.add(i + 8 * j)),
                                _mm256_loadu_ps(pb.add(i + 8 * j)),
                            )
                        };
                        let $s = *s;
                        *s = $body;
                    }
                    i += 32;
                }
                while i + 8 <= n {
                    // SAFETY: i + 8 ≤ n ≤ a.len(): the 8 floats at i lie within a.
                    let $x = unsafe { _mm256_loadu_ps(pa.add(i)) };
                    // SAFETY: i + 8 ≤ n ≤ b.len(), as for a.
                    let $y = unsafe { _mm256_loadu_ps(pb.add(i)) };
                    let $s = acc[0];
                    acc[0] = $body;
                    i += 8;
                }
                let s = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
                let mut total = hsum256(s);
                while i < n {
                    total += $scalar(a[i], b[i]);
                    i += 1;
                }
                total
            }
        };
    }

    kernel256!(
        dot_avx2,
        |s, x, y| _mm256_fmadd_ps(x, y, s),
        |x: f32, y: f32| x * y
    );
    kernel256!(
        l2_avx2,
        |s, x, y| {
            let d = _mm256_sub_ps(x, y);
            _mm256_fmadd_ps(d, d, s)
        },
        |x: f32, y: f32| (x - y) * (x - y)
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn all_kernels_agree_with_a_plain_loop() {
        let mut rng = Rng::new(3);
        for n in [0, 1, 7, 8, 15, 16, 17, 31, 33, 64, 65, 100, 256, 7168] {
            let a: Vec<f32> = (0..n).map(|_| rng.normal()).collect();
            let b: Vec<f32> = (0..n).map(|_| rng.normal()).collect();
            let d: f64 = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (*x as f64) * (*y as f64))
                .sum();
            let l: f64 = a
                .iter()
                .zip(&b)
                .map(|(x, y)| ((x - y) as f64).powi(2))
                .sum();
            let tol = 1e-4 * (n as f64).max(1.0);
            assert!((dot(&a, &b) as f64 - d).abs() < tol, "dot n={n}");
            assert!((l2sq(&a, &b) as f64 - l).abs() < tol, "l2 n={n}");
            assert!((dot_portable(&a, &b) as f64 - d).abs() < tol);
            let four = [&b[..], &a[..], &b[..], &a[..]];
            let (d4, l4) = (dot4(&a, four), l2sq4(&a, four));
            let aa: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum();
            assert!(
                (d4[0] as f64 - d).abs() < tol && (d4[1] as f64 - aa).abs() < tol,
                "dot4 n={n}"
            );
            assert!(
                (l4[2] as f64 - l).abs() < tol && l4[3].abs() < 1e-6,
                "l2sq4 n={n}"
            );
            assert!((l2_portable(&a, &b) as f64 - l).abs() < tol);
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU supports AVX2 and FMA (checked just above), the kernels'
                // one precondition.
                let (x, y) = unsafe { (x86::dot_avx2(&a, &b), x86::l2_avx2(&a, &b)) };
                assert!((x as f64 - d).abs() < tol && (y as f64 - l).abs() < tol);
            }
        }
    }
}
