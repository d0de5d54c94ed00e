use std::time::Instant;
fn main() {
    for (m, n, k) in [
        (32usize, 4096usize, 288usize),
        (32, 4096, 27),
        (288, 4096, 32),
        (32, 288, 4096),
        (32, 1024, 288),
        (32, 16384, 288),
    ] {
        let a = vec![0.1f32; m * k];
        let b = vec![0.2f32; k * n];
        let mut c = vec![0.0f32; m * n];
        let reps = 50;
        for par in [false, true] {
            let t0 = Instant::now();
            for _ in 0..reps {
                unsafe {
                    gemm::gemm(
                        m,
                        n,
                        k,
                        c.as_mut_ptr(),
                        1,
                        n as isize,
                        false,
                        a.as_ptr(),
                        1,
                        k as isize,
                        b.as_ptr(),
                        1,
                        n as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        if par {
                            gemm::Parallelism::Rayon(2)
                        } else {
                            gemm::Parallelism::None
                        },
                    );
                }
            }
            let s = t0.elapsed().as_secs_f64() / reps as f64;
            println!(
                "m={m} n={n} k={k} par={par}: {:.3} ms, {:.1} GFLOPS",
                s * 1e3,
                2.0 * (m * n * k) as f64 / s / 1e9
            );
        }
    }
}
