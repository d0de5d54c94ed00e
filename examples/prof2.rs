use grasplab::learner::conv::{self, Geom};
use std::time::Instant;
fn t<R>(name: &str, n: u32, mut f: impl FnMut() -> R) {
    f();
    let t0 = Instant::now();
    for _ in 0..n {
        let _ = f();
    }
    println!(
        "{name}: {:.2} ms",
        t0.elapsed().as_secs_f64() * 1e3 / n as f64
    );
}
fn main() {
    grasplab::retain_freed_memory();
    for (c, h, o) in [(3usize, 64usize, 32usize), (32, 32, 32), (32, 16, 32)] {
        let g = Geom {
            batch: 256,
            cin: c,
            h,
            w: h,
            cout: o,
            k: 3,
            stride: 2,
            pad: 1,
        };
        let x = vec![0.5f32; 256 * c * h * h];
        let w = vec![0.1f32; o * c * 9];
        let b = vec![0.0f32; o];
        let dy = vec![0.1f32; 256 * o * g.ho() * g.wo()];
        let gf = 2.0 * (256 * g.hw_out() * o * c * 9) as f64 / 1e9;
        println!("layer c={c} h={h}: {gf:.2} GFLOP");
        t("  fwd", 30, || conv::forward(&x, &w, Some(&b), &g));
        t("  bwd w", 20, || conv::backward(&x, &w, &dy, &g, false));
        t("  bwd w+x", 20, || conv::backward(&x, &w, &dy, &g, true));
    }
}
