use burn::module::Module;
use burn::tensor::{Device, Distribution, Tensor};
use grasplab::learner::maximizer::Maximizer;
use grasplab::learner::qnet::QNetConfig;
use grasplab::learner::qtopt::TrainFile;
use std::time::Instant;
fn t<R>(name: &str, n: u32, mut f: impl FnMut() -> R) {
    f();
    let t0 = Instant::now();
    for _ in 0..n {
        let _ = f();
    }
    println!(
        "{name}: {:.1} ms",
        t0.elapsed().as_secs_f64() * 1e3 / n as f64
    );
}
fn main() {
    grasplab::retain_freed_memory();
    let d = Device::flex();
    let ad = d.clone().autodiff();
    let net = QNetConfig::default().init(64, &ad);
    let ev = net.valid();
    let obs = Tensor::<4>::random([256, 4, 64, 64], Distribution::Default, &d);
    let tt = Tensor::<1>::zeros([256], &d);
    t("eval encode", 5, || {
        ev.encode(obs.clone(), tt.clone()).into_data()
    });
    t("eval features", 5, || {
        ev.features(obs.clone(), tt.clone()).into_data()
    });
    let enc = ev.encode(obs.clone(), tt.clone());
    let m: Maximizer = TrainFile::default().maximizer();
    let ids: Vec<u32> = (0..256).collect();
    t("pso search", 5, || {
        m.search(1, &ids, &d, |x| ev.head(enc.clone(), x))
            .value
            .into_data()
    });
    let a = Tensor::<3>::random([256, 16, 4], Distribution::Uniform(-1.0, 1.0), &d);
    t("head 16", 10, || {
        ev.head(enc.clone(), a.clone()).into_data()
    });
    t("train encode fwd", 5, || {
        net.encode(obs.clone(), tt.clone()).into_data()
    });
    t("train encode fwd+bwd", 5, || {
        let e = net.encode(obs.clone(), tt.clone());
        e.sum().backward()
    });
    t("train features fwd+bwd", 5, || {
        let e = net.features(obs.clone(), tt.clone());
        e.sum().backward()
    });
}
