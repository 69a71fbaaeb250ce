//! shaders/optim.wgsl against reference::optim.

use odgpu::kernels::optim::{self as k, AdamW};
use odgpu::kernels::reduce;
use odgpu::reference::optim as cpu;

use crate::common::*;

#[test]
fn adamw_update_matches_reference_over_steps() {
    with_gpu(|gpu| {
        let cfg = AdamW { lr: 1e-2, ..AdamW::default() };
        for &n in &[1usize, 255, 1000] {
            let mut p = rounded(&rand_vec(n, 1));
            let (mut m, mut v) = (vec![0.0; n], vec![0.0; n]);
            let tp = upload(gpu, &[n], &p);
            let (tm, tv) = (gpu.zeros(&[n]).unwrap(), gpu.zeros(&[n]).unwrap());
            for step in 1..=5u32 {
                let g = rounded(&rand_vec(n, 10 + step as u64));
                k::adamw_update(gpu, &cfg, step, &tp, &upload(gpu, &[n], &g), &tm, &tv).unwrap();
                cpu::adamw_update(&cfg, step, &mut p, &g, &mut m, &mut v);
            }
            assert_close("adamw param", &read(gpu, &tp), &p, 1e-6, 1e-5);
            assert_close("adamw m", &read(gpu, &tm), &m, 1e-7, 1e-5);
            assert_close("adamw v", &read(gpu, &tv), &v, 1e-8, 1e-4);
        }
    });
}

#[test]
fn clip_grad_scales_by_the_global_norm() {
    with_gpu(|gpu| {
        for max_norm in [1.0, 1e3] {
            let a = rounded(&rand_vec(300, 1));
            let b = rounded(&rand_vec(40, 2));
            let (ta, tb) = (upload(gpu, &[300], &a), upload(gpu, &[40], &b));
            let nsq = gpu.empty(&[1]).unwrap();
            reduce::sum_squares_into(gpu, &ta, &nsq, false).unwrap();
            reduce::sum_squares_into(gpu, &tb, &nsq, true).unwrap();
            k::clip_grad(gpu, &ta, &nsq, max_norm).unwrap();
            k::clip_grad(gpu, &tb, &nsq, max_norm).unwrap();
            let norm = odgpu::reference::reduce::l2_norm(&[&a, &b]);
            let coef = cpu::clip_coefficient(norm, max_norm as f64);
            assert!(max_norm > 100.0 || coef < 1.0, "this case must clip");
            let want: Vec<f64> = a.iter().map(|v| v * coef).collect();
            assert_close("clip_grad", &read(gpu, &ta), &want, 1e-7, 1e-5);
        }
    });
}
