//! The losses against hand-computed values, and their gradients against finite differences.

use candle_core::{Device, Tensor, Var};
use pthink_trainer::losses::*;

fn close(a: f32, b: f32, tol: f32) {
    assert!((a - b).abs() <= tol * (1.0 + b.abs()), "{a} vs {b}");
}

/// Log-softmax rows for a 2-token instruction over a vocabulary of 4 (eos = 3).
fn rows() -> (Tensor, Vec<u32>) {
    let p: [[f32; 4]; 3] = [
        [0.5, 0.2, 0.2, 0.1],
        [0.1, 0.6, 0.1, 0.2],
        [0.2, 0.2, 0.1, 0.5],
    ];
    let v: Vec<f32> = p.iter().flatten().map(|x| x.ln()).collect();
    (
        Tensor::from_vec(v, (3, 4), &Device::Cpu).unwrap(),
        vec![0, 1],
    )
}

#[test]
fn prefix_ce_matches_hand_computation() {
    let (lsm, ins) = rows();
    let ce: Vec<f32> = prefix_ce(&lsm, &ins, 3).unwrap().to_vec1().unwrap();
    // CE_0 = -log p(eos | .) = -ln 0.1; CE_1 = -(ln 0.5 + ln 0.2); CE_2 = -(ln 0.5 + ln 0.6 + ln 0.5).
    close(ce[0], -(0.1f32).ln(), 1e-6);
    close(ce[1], -((0.5f32).ln() + (0.2f32).ln()), 1e-6);
    close(
        ce[2],
        -((0.5f32).ln() + (0.6f32).ln() + (0.5f32).ln()),
        1e-6,
    );
}

#[test]
fn prefix_terms_and_k_hat_match_hand_computation() {
    let ce = Tensor::new(&[2.0f32, 1.0, 3.0], &Device::Cpu).unwrap();
    for tau in [1.0f64, 0.5] {
        let t = prefix_terms(&ce, tau).unwrap();
        let w: Vec<f64> = [2.0f64, 1.0, 3.0]
            .iter()
            .map(|c| (-c / tau).exp())
            .collect();
        let z: f64 = w.iter().sum();
        let k_hat: f64 = w
            .iter()
            .enumerate()
            .map(|(i, x)| (i + 1) as f64 * x / z)
            .sum();
        close(t.k_hat.to_scalar::<f32>().unwrap(), k_hat as f32, 1e-5);
        close(
            t.loss.to_scalar::<f32>().unwrap(),
            (-tau * z.ln()) as f32,
            1e-5,
        );
        let lp: Vec<f32> = t.log_p.to_vec1().unwrap();
        for (i, x) in w.iter().enumerate() {
            close(lp[i], (x / z).ln() as f32, 1e-5);
        }
    }
}

#[test]
fn mono_counts_only_decreases_over_ordered_pairs() {
    let s = |x: f32| Tensor::new(x, &Device::Cpu).unwrap();
    // t: 0 -> 3.0, 2 -> 5.0, 5 -> 4.0. Pairs (0,2): 0; (0,5): 0; (2,5): 1. Mean 1/3.
    let v = vec![(0, s(3.0)), (2, s(5.0)), (5, s(4.0))];
    close(
        mono(&v).unwrap().unwrap().to_scalar::<f32>().unwrap(),
        1.0 / 3.0,
        1e-6,
    );
    // Given out of order, the same value.
    let v = vec![(5, s(4.0)), (0, s(3.0)), (2, s(5.0))];
    close(
        mono(&v).unwrap().unwrap().to_scalar::<f32>().unwrap(),
        1.0 / 3.0,
        1e-6,
    );
    assert!(mono(&[(1, s(1.0))]).unwrap().is_none());
}

/// d(loss)/d(logits) by backprop against central differences, for L_prefix + k_hat.
#[test]
fn sapp_gradients_match_finite_differences() {
    let logits0: Vec<f32> = (0..12)
        .map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.3)
        .collect();
    let ins = [0u32, 2];
    let f = |x: &Tensor| -> Tensor {
        let lsm = log_softmax(x).unwrap();
        let ce = prefix_ce(&lsm, &ins, 3).unwrap();
        let t = prefix_terms(&ce.narrow(0, 1, 2).unwrap(), 1.0).unwrap();
        (t.loss + (t.k_hat * 0.7).unwrap()).unwrap()
    };
    let v = Var::from_vec(logits0.clone(), (3, 4), &Device::Cpu).unwrap();
    let g = f(v.as_tensor()).backward().unwrap();
    let grad: Vec<f32> = g
        .get(v.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let h = 1e-2f32;
    for i in 0..12 {
        let mut a = logits0.clone();
        let mut b = logits0.clone();
        a[i] += h;
        b[i] -= h;
        let fa = f(&Tensor::from_vec(a, (3, 4), &Device::Cpu).unwrap())
            .to_scalar::<f32>()
            .unwrap();
        let fb = f(&Tensor::from_vec(b, (3, 4), &Device::Cpu).unwrap())
            .to_scalar::<f32>()
            .unwrap();
        let fd = (fa - fb) / (2.0 * h);
        assert!(
            (fd - grad[i]).abs() < 2e-3,
            "logit {i}: backprop {} vs finite difference {fd}",
            grad[i]
        );
    }
}

#[test]
fn mono_gradient_matches_finite_differences() {
    let k0 = [3.0f32, 5.0, 4.0];
    let f = |k: &[Tensor]| {
        mono(&[(0, k[0].clone()), (2, k[1].clone()), (5, k[2].clone())])
            .unwrap()
            .unwrap()
    };
    let vars: Vec<Var> = k0
        .iter()
        .map(|&x| Var::new(x, &Device::Cpu).unwrap())
        .collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let g = f(&ts).backward().unwrap();
    let h = 1e-2;
    for (i, var) in vars.iter().enumerate() {
        let eval = |d: f32| {
            let ts: Vec<Tensor> = k0
                .iter()
                .enumerate()
                .map(|(j, &x)| Tensor::new(if i == j { x + d } else { x }, &Device::Cpu).unwrap())
                .collect();
            f(&ts).to_scalar::<f32>().unwrap()
        };
        let fd = (eval(h) - eval(-h)) / (2.0 * h);
        let bp = g
            .get(var.as_tensor())
            .map(|t| t.to_scalar::<f32>().unwrap())
            .unwrap_or(0.0);
        assert!((fd - bp).abs() < 1e-3, "k {i}: {bp} vs {fd}");
    }
}

#[test]
fn rewards_on_hand_made_chunks() {
    let actions: [u32; 10] = [10, 11, 12, 13, 14, 15, 16, 17, 18, 19];
    assert_eq!(r_act(&[10, 11, 12], &[10, 11, 12]), 3.0);
    assert_eq!(r_act(&[10, 13, 12], &[10, 11, 12]), 1.0);
    assert_eq!(r_act(&[11, 11, 12], &[10, 11, 12]), 0.0);
    assert_eq!(r_fmt(&[10, 11, 19], &actions, 3), 1.0);
    assert_eq!(r_fmt(&[10, 3, 19], &actions, 3), 0.0);
    assert_eq!(r_fmt(&[10, 11], &actions, 3), 0.0);
    assert_eq!(r_len(5, 5, 0.1), 1.0);
    assert_eq!(r_len(0, 5, 0.1), 1.0);
    assert!((r_len(8, 5, 0.1) + 0.3).abs() < 1e-6);
}

#[test]
fn advantages_are_group_normalised() {
    let a = advantages(&[1.0, 2.0, 3.0, 6.0]);
    // mean 3, population std sqrt((4 + 1 + 0 + 9) / 4) = sqrt(3.5).
    let s = 3.5f32.sqrt();
    for (x, r) in a.iter().zip([1.0f32, 2.0, 3.0, 6.0]) {
        close(*x, (r - 3.0) / (s + 1e-6), 1e-5);
    }
    assert!(advantages(&[2.0, 2.0, 2.0, 2.0])
        .iter()
        .all(|x| x.abs() < 1e-6));
}

#[test]
fn surrogate_clips_and_has_the_right_gradient() {
    let eps = 0.28;
    // rho = 1.5 (clipped at 1.28 for A > 0), 0.5 (clipped at 0.72 for A < 0 -> min picks 0.72*A... )
    let lr = [1.5f32.ln(), 0.5f32.ln(), 1.1f32.ln(), 0.9f32.ln()];
    let adv = [1.0f32, -1.0, 2.0, -0.5];
    let v = Var::from_vec(lr.to_vec(), 4, &Device::Cpu).unwrap();
    let loss = surrogate(v.as_tensor(), &adv, eps).unwrap();
    // min(rho A, clip(rho) A): 1.28*1 ; min(-0.5, -0.72) = -0.72 ; 2.2 ; min(-0.45, -0.45) = -0.45.
    let expect = -(1.28 - 0.72 + 2.2 - 0.45) / 4.0;
    close(loss.to_scalar::<f32>().unwrap(), expect, 1e-5);
    let g: Vec<f32> = loss
        .backward()
        .unwrap()
        .get(v.as_tensor())
        .unwrap()
        .to_vec1()
        .unwrap();
    // Clipped terms have no gradient; the others d/dlr = -rho A / 4.
    close(g[0], 0.0, 1e-6);
    close(g[1], 0.0, 1e-6);
    close(g[2], -1.1 * 2.0 / 4.0, 1e-5);
    close(g[3], -0.9 * -0.5 / 4.0, 1e-5);
}

#[test]
fn time_prior_is_a_cross_entropy_with_a_gaussian() {
    let lp = Tensor::new(&[0.2f32.ln(), 0.5f32.ln(), 0.3f32.ln()], &Device::Cpu).unwrap();
    let q: Vec<f64> = [1.0f64, 2.0, 3.0]
        .iter()
        .map(|k| (-(k - 2.0f64).powi(2) / 2.0).exp())
        .collect();
    let z: f64 = q.iter().sum();
    let expect: f64 = -q
        .iter()
        .zip([0.2f64, 0.5, 0.3])
        .map(|(q, p)| q / z * p.ln())
        .sum::<f64>();
    close(
        time_prior(&lp, 2.0, 1.0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap(),
        expect as f32,
        1e-5,
    );
}
