//! The flex conv2d (src/learner/conv.rs): its kernels against direct loops, its autodiff op
//! against burn's own conv2d and generic backward, on awkward sizes; thread-count
//! independence; BatchNorm folding in the eval-mode encoder.

use burn::module::Module;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use grasplab::learner::conv::{self, Geom, reference};
use grasplab::learner::qnet::QNetConfig;

fn seeded(n: usize, seed: u32) -> Vec<f32> {
    (0..n as u32)
        .map(|i| grasplab::rng::draw_range(grasplab::rng::stream_key(7, seed, 3), i, -1.0, 1.0))
        .collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Awkward shapes: odd sides, channel counts that are not multiples of anything, stride 1
/// and 2, padding 0..2, kernels 1, 3 and 5, and a batch that does not fill a chunk.
fn geoms() -> Vec<Geom> {
    let g = |batch, cin, h, w, cout, k, stride, pad| Geom {
        batch,
        cin,
        h,
        w,
        cout,
        k,
        stride,
        pad,
    };
    vec![
        g(3, 5, 11, 9, 7, 3, 2, 1),
        g(2, 3, 13, 13, 4, 3, 1, 1),
        g(5, 2, 7, 10, 3, 5, 2, 2),
        g(1, 4, 6, 5, 6, 1, 1, 0),
        g(4, 3, 9, 9, 5, 3, 2, 0),
        // enough images to span several chunks (Ho Wo = 64 -> 64 images a chunk)
        g(131, 3, 16, 16, 5, 3, 2, 1),
    ]
}

#[test]
fn kernels_match_direct_loops() {
    for (i, g) in geoms().into_iter().enumerate() {
        let x = seeded(g.batch * g.cin * g.h * g.w, 1 + i as u32);
        let w = seeded(g.cout * g.cin * g.k * g.k, 100 + i as u32);
        let b = seeded(g.cout, 200 + i as u32);
        let dy = seeded(g.batch * g.cout * g.ho() * g.wo(), 300 + i as u32);
        let y = conv::forward(&x, &w, Some(&b), &g);
        let y_ref = reference::forward(&x, &w, &b, &g);
        assert!(max_abs_diff(&y, &y_ref) < 1e-4, "forward {g:?}");
        let gr = conv::backward(&x, &w, &dy, &g, true);
        let (dx, dw, db) = reference::backward(&x, &w, &dy, &g);
        let scale = 1.0 + (g.batch * g.ho() * g.wo()) as f32 / 64.0;
        assert!(max_abs_diff(gr.x.as_ref().unwrap(), &dx) < 1e-4, "dx {g:?}");
        assert!(max_abs_diff(&gr.w, &dw) < 1e-4 * scale, "dw {g:?}");
        assert!(max_abs_diff(&gr.bias, &db) < 1e-4 * scale, "db {g:?}");
        // without the input gradient, the same weight gradient
        let gr2 = conv::backward(&x, &w, &dy, &g, false);
        assert!(gr2.x.is_none());
        assert_eq!(gr2.w, gr.w);
    }
}

#[test]
fn gradients_do_not_depend_on_the_thread_count() {
    let g = Geom {
        batch: 37,
        cin: 6,
        h: 17,
        w: 15,
        cout: 9,
        k: 3,
        stride: 2,
        pad: 1,
    };
    let x = seeded(g.batch * g.cin * g.h * g.w, 1);
    let w = seeded(g.cout * g.cin * 9, 2);
    let dy = seeded(g.batch * g.cout * g.ho() * g.wo(), 3);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let y = conv::forward(&x, &w, None, &g);
            let gr = conv::backward(&x, &w, &dy, &g, true);
            (y, gr.x.unwrap(), gr.w, gr.bias)
        })
    };
    let one = run(1);
    for t in [2, 3, 5] {
        assert!(run(t) == one, "results differ between 1 and {t} threads");
    }
}

/// burn's conv2d (flex forward, burn-backend's generic backward) is the reference for the
/// autodiff op: same outputs and the same gradients of a loss that weights every output.
#[test]
fn autodiff_op_matches_burns_conv2d_and_generic_backward() {
    let ad = Device::flex().autodiff();
    for (i, g) in geoms().into_iter().enumerate() {
        let mk = |v: Vec<f32>, s: [usize; 4]| Tensor::<4>::from_data(TensorData::new(v, s), &ad);
        let x_shape = [g.batch, g.cin, g.h, g.w];
        let w_shape = [g.cout, g.cin, g.k, g.k];
        let xv = seeded(x_shape.iter().product(), 10 + i as u32);
        let wv = seeded(w_shape.iter().product(), 20 + i as u32);
        let bv = seeded(g.cout, 30 + i as u32);
        let out_shape = [g.batch, g.cout, g.ho(), g.wo()];
        let weights = Tensor::<4>::from_data(
            TensorData::new(seeded(out_shape.iter().product(), 40 + i as u32), out_shape),
            &ad,
        );
        let run = |ours: bool| {
            let x = mk(xv.clone(), x_shape).require_grad();
            let w = mk(wv.clone(), w_shape).require_grad();
            let b =
                Tensor::<1>::from_data(TensorData::new(bv.clone(), [g.cout]), &ad).require_grad();
            let y = if ours {
                conv::conv2d(x.clone(), w.clone(), b.clone(), g.stride, g.pad)
            } else {
                burn::tensor::module::conv2d(
                    x.clone(),
                    w.clone(),
                    Some(b.clone()),
                    ConvOptions::new([g.stride; 2], [g.pad; 2], [1, 1], 1),
                )
            };
            let loss = (y.clone() * weights.clone()).sum();
            let grads = loss.backward();
            let v = |t: Tensor<4>| t.into_data().try_into_vec::<f32>().unwrap();
            (
                v(y.without_autodiff()),
                v(x.grad(&grads).unwrap()),
                v(w.grad(&grads).unwrap()),
                b.grad(&grads)
                    .unwrap()
                    .into_data()
                    .try_into_vec::<f32>()
                    .unwrap(),
            )
        };
        let (y1, dx1, dw1, db1) = run(true);
        let (y0, dx0, dw0, db0) = run(false);
        let scale = 1.0 + (g.batch * g.ho() * g.wo()) as f32 / 64.0;
        assert!(max_abs_diff(&y1, &y0) < 1e-4, "y {g:?}");
        assert!(max_abs_diff(&dx1, &dx0) < 1e-4, "dx {g:?}");
        assert!(max_abs_diff(&dw1, &dw0) < 1e-4 * scale, "dw {g:?}");
        assert!(max_abs_diff(&db1, &db0) < 1e-4 * scale, "db {g:?}");
    }
}

#[test]
fn plain_and_untracked_inputs_take_the_flex_path() {
    let d = Device::flex();
    let x = Tensor::<4>::random([2, 3, 9, 9], Distribution::Default, &d);
    let w = Tensor::<4>::random([4, 3, 3, 3], Distribution::Default, &d);
    let b = Tensor::<1>::random([4], Distribution::Default, &d);
    assert!(conv::uses_fast_path(&x, &w, &b));
    // plain observation into an autodiff network: the input is an untracked leaf
    let ad = d.clone().autodiff();
    let wa = Tensor::<4>::random([4, 3, 3, 3], Distribution::Default, &ad).require_grad();
    let ba = Tensor::<1>::random([4], Distribution::Default, &ad).require_grad();
    assert!(conv::uses_fast_path(&x, &wa, &ba));
    let y = conv::conv2d(x.clone(), wa.clone(), ba.clone(), 2, 1);
    let grads = y.sum().backward();
    assert!(wa.grad(&grads).is_some() && ba.grad(&grads).is_some());
}

/// The eval-mode encoder folds BatchNorm into the conv; it must equal conv, then BatchNorm
/// with the running statistics.
#[test]
fn eval_encoder_with_folded_batchnorm_equals_the_unfolded_one() {
    let d = Device::flex();
    let ad = d.clone().autodiff();
    let net = QNetConfig::default().init(20, &ad);
    // move the running statistics away from (0, 1) with a few training forwards
    for k in 0..3 {
        let obs = Tensor::<4>::random(
            [6, 4, 20, 20],
            Distribution::Uniform(0.0, 2.0 + k as f64),
            &ad,
        );
        let t = Tensor::<1>::zeros([6], &ad);
        let _ = net.encode(obs, t);
    }
    let eval = net.valid();
    let obs = Tensor::<4>::random([5, 4, 20, 20], Distribution::Default, &d);
    let t = Tensor::<1>::full([5], 0.25, &d);
    let folded = eval.features(obs.clone(), t.clone());
    let unfolded = eval.features_unfolded(obs, t);
    let a = folded.into_data().try_into_vec::<f32>().unwrap();
    let b = unfolded.into_data().try_into_vec::<f32>().unwrap();
    assert!(max_abs_diff(&a, &b) < 1e-4, "{}", max_abs_diff(&a, &b));
}

/// The fused training BatchNorm (+ ReLU) against burn's `batch_norm_train` (+ relu): output,
/// batch statistics and the three gradients, on odd shapes.
#[test]
fn fused_batchnorm_matches_burns_batch_norm_train() {
    use grasplab::learner::batchnorm::batch_norm_act_train;
    let ad = Device::flex().autodiff();
    for (i, shape) in [[3usize, 5, 7, 9], [4, 3, 1, 13], [2, 7, 6, 5]]
        .into_iter()
        .enumerate()
    {
        for relu in [true, false] {
            let n: usize = shape.iter().product();
            let xv = seeded(n, 50 + i as u32)
                .into_iter()
                .map(|v| 3.0 * v + 0.5)
                .collect::<Vec<_>>();
            let gv = seeded(shape[1], 60 + i as u32);
            let bv = seeded(shape[1], 70 + i as u32);
            let wv = seeded(n, 80 + i as u32);
            let weights = Tensor::<4>::from_data(TensorData::new(wv, shape), &ad);
            let run = |ours: bool| {
                let x =
                    Tensor::<4>::from_data(TensorData::new(xv.clone(), shape), &ad).require_grad();
                let g = Tensor::<1>::from_data(TensorData::new(gv.clone(), [shape[1]]), &ad)
                    .require_grad();
                let b = Tensor::<1>::from_data(TensorData::new(bv.clone(), [shape[1]]), &ad)
                    .require_grad();
                let (y, mean, var) = if ours {
                    let r = batch_norm_act_train(x.clone(), g.clone(), b.clone(), 1e-5, relu);
                    (r.output, r.mean, r.variance)
                } else {
                    let r = burn::tensor::module::batch_norm_train(
                        x.clone(),
                        g.clone(),
                        b.clone(),
                        1e-5,
                    );
                    let y = if relu {
                        burn::tensor::activation::relu(r.output)
                    } else {
                        r.output
                    };
                    (y, r.mean.without_autodiff(), r.variance.without_autodiff())
                };
                let grads = (y.clone() * weights.clone()).sum().backward();
                let v4 = |t: Tensor<4>| t.into_data().try_into_vec::<f32>().unwrap();
                let v1 = |t: Tensor<1>| t.into_data().try_into_vec::<f32>().unwrap();
                (
                    v4(y.without_autodiff()),
                    v1(mean),
                    v1(var),
                    v4(x.grad(&grads).unwrap()),
                    v1(g.grad(&grads).unwrap()),
                    v1(b.grad(&grads).unwrap()),
                )
            };
            let a = run(true);
            let b = run(false);
            let tag = format!("{shape:?} relu {relu}");
            assert!(max_abs_diff(&a.0, &b.0) < 1e-4, "y {tag}");
            assert!(max_abs_diff(&a.1, &b.1) < 1e-4, "mean {tag}");
            assert!(max_abs_diff(&a.2, &b.2) < 1e-3, "var {tag}");
            assert!(max_abs_diff(&a.3, &b.3) < 1e-4, "dx {tag}");
            assert!(max_abs_diff(&a.4, &b.4) < 1e-3, "dgamma {tag}");
            assert!(max_abs_diff(&a.5, &b.5) < 1e-3, "dbeta {tag}");
        }
    }
}

/// The whole encoder, fast path against burn's modules (qnet.conv = "burn"), in training
/// mode: the same features, the same running statistics afterwards, the same gradients.
#[test]
fn training_encoder_matches_burns_modules() {
    use grasplab::learner::qnet::ConvImpl;
    use grasplab::learner::qtopt::float_tensors;
    let d = Device::flex();
    let ad = d.clone().autodiff();
    // two nets with the same parameters (a clone would share the running statistics)
    let fast = QNetConfig::default().init(21, &ad);
    let slow = QNetConfig::default()
        .init(21, &ad)
        .load_record(fast.clone().into_record())
        .with_conv(ConvImpl::Burn);
    assert!(
        float_tensors(&fast) == float_tensors(&slow),
        "same parameters"
    );
    let obs = Tensor::<4>::random([7, 4, 21, 21], Distribution::Default, &d);
    let t = Tensor::<1>::full([7], 0.5, &d);
    // features, then one plain SGD step (lr 1: the parameters move by minus the gradient)
    let run = |net: grasplab::learner::qnet::QNet| {
        let f = net.encode(obs.clone(), t.clone());
        let grads = (f.clone() * f.clone()).sum().backward();
        let g = burn::optim::GradientsParams::from_grads(grads, &net);
        let mut sgd = burn::optim::SgdConfig::new().init();
        let net = sgd.step(1.0, net, g);
        (
            f.without_autodiff()
                .into_data()
                .try_into_vec::<f32>()
                .unwrap(),
            float_tensors(&net),
        )
    };
    let (fa, sa) = run(fast);
    let (fb, sb) = run(slow);
    assert!(max_abs_diff(&fa, &fb) < 1e-4, "{}", max_abs_diff(&fa, &fb));
    assert_eq!(sa.len(), sb.len());
    for (x, y) in sa.iter().zip(&sb) {
        let scale = 1.0 + x.iter().map(|v| v.abs()).fold(0.0, f32::max);
        assert!(
            max_abs_diff(x, y) < 1e-4 * scale,
            "parameters or statistics differ"
        );
    }
}
