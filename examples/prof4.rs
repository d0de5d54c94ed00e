use burn::tensor::{Device, Distribution, Tensor};
use grasplab::learner::qnet::QNetConfig;
use std::time::Instant;
fn main() {
    grasplab::retain_freed_memory();
    let d = Device::flex();
    let ad = d.clone().autodiff();
    let net = QNetConfig::default().init(64, &ad);
    let obs = Tensor::<4>::random([256, 4, 64, 64], Distribution::Default, &d);
    let tt = Tensor::<1>::zeros([256], &d);
    let which = std::env::args().nth(1).unwrap_or_default();
    for i in 0..12 {
        let t0 = Instant::now();
        match which.as_str() {
            "features" => {
                let e = net.features(obs.clone(), tt.clone());
                let _ = e.sum().backward();
            }
            _ => {
                let e = net.encode(obs.clone(), tt.clone());
                let _ = e.sum().backward();
            }
        }
        if i >= 2 {
            println!("{:.1} ms", t0.elapsed().as_secs_f64() * 1e3);
        }
    }
}
