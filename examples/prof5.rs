use burn::nn::BatchNormConfig;
use burn::tensor::{Device, Distribution, Tensor, activation::relu};
use std::time::Instant;
fn t(name: &str, mut f: impl FnMut()) {
    f();
    f();
    let t0 = Instant::now();
    for _ in 0..10 {
        f();
    }
    println!("{name}: {:.1} ms", t0.elapsed().as_secs_f64() * 1e2);
}
fn main() {
    grasplab::retain_freed_memory();
    let d = Device::flex();
    let ad = d.clone().autodiff();
    let bn = BatchNormConfig::new(32).init(&ad);
    let xv = Tensor::<4>::random([256, 32, 32, 32], Distribution::Default, &d);
    let xa = Tensor::<4>::random([256, 32, 32, 32], Distribution::Default, &ad);
    t("bn fwd+bwd", || {
        let x = xa.clone().require_grad();
        let y = bn.forward(x);
        let _ = y.sum().backward();
    });
    t("relu fwd+bwd", || {
        let x = xa.clone().require_grad();
        let y = relu(x);
        let _ = y.sum().backward();
    });
    t("sum bwd only", || {
        let x = xa.clone().require_grad();
        let _ = x.sum().backward();
    });
    t("bn eval plain", || {
        let _ = bn.valid_forward(xv.clone());
    });
    t("relu plain", || {
        let _ = relu(xv.clone()).into_data();
    });
    t("mul plain", || {
        let _ = (xv.clone() * 2.0).into_data();
    });
    let w = Tensor::<2>::random([2112, 64], Distribution::Default, &d);
    let f = Tensor::<2>::random([256, 2112], Distribution::Default, &d);
    t("fc1 matmul plain", || {
        let _ = f.clone().matmul(w.clone()).into_data();
    });
    let f4 = Tensor::<4>::random([256, 32, 8, 8], Distribution::Default, &d);
    let tt = Tensor::<4>::random([256, 1, 8, 8], Distribution::Default, &d);
    t("cat+reshape+matmul", || {
        let c = Tensor::cat(vec![f4.clone(), tt.clone()], 1).reshape([256, 2112]);
        let _ = c.matmul(w.clone()).into_data();
    });
}
trait VF {
    fn valid_forward(&self, x: Tensor<4>) -> Tensor<4>;
}
impl VF for burn::nn::BatchNorm {
    fn valid_forward(&self, x: Tensor<4>) -> Tensor<4> {
        use burn::module::Module;
        self.valid().forward(x)
    }
}
