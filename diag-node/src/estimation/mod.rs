//! Numerical building blocks of the leak diagnosis (paper Sections IV, V, VII, VIII).
//!
//! Every block is sans-IO and deterministic: time enters as sample indices or a sample period,
//! memory is allocated at construction only, and the per-sample paths use fixed-size nalgebra
//! matrices (`SMatrix`/`SVector`) or plain arrays. Design-time routines (Riccati solution,
//! ARX/AIC fitting, eigenvalues) may use `DMatrix`.
//!
//! - [`kalman`]: steady-state Kalman filter with the Riccati gain and the input delay, eqs.
//!   (8)-(13) and (18)-(19), state-space builders from ARX models, noise covariance estimation.
//! - [`detect`]: decisions on the residual: sliding-window likelihood ratio test (eqs. 14-15)
//!   and two-sided CUSUM, with the threshold helpers (inverse normal CDF, Siegmund ARL).
//! - [`rls`]: recursive least squares with forgetting, eqs. (22)-(25), Bierman UD form.
//! - [`arx`]: offline batch least-squares ARX fits and order selection by AIC plus the pole
//!   locations (Sections V and VII).
//! - [`ekf`]: extended Kalman filter on the nonlinear model (2)-(4) with the leak orifice area
//!   as an augmented random-walk state (the extension called for in Section IX).

pub mod arx;
pub mod detect;
pub mod ekf;
pub mod kalman;
mod linalg;
pub mod rls;

#[cfg(test)]
mod timing {
    //! Per-sample cost of the blocks. Run with
    //! `cargo test -p diag-node --release --lib estimation::timing -- --ignored --nocapture`.
    use super::*;
    use nalgebra::{SMatrix, SVector};
    use std::hint::black_box;
    use std::time::Instant;

    const N_STEPS: usize = 1_000_000;

    fn report(name: &str, start: Instant) -> f64 {
        let ns = start.elapsed().as_nanos() as f64 / N_STEPS as f64;
        println!("{name}: {ns:.1} ns per update");
        ns
    }

    #[test]
    #[ignore]
    fn per_update_cost_is_below_one_microsecond_each() {
        // KF: 6 states, 2 outputs (flow ARX(2) -> 2-sample delay line -> tank ARX(2)).
        let flow = kalman::ss_from_arx::<2>(&[1.2, -0.35], &[0.4, 0.1], 1, 0.0).unwrap();
        let tank = kalman::ss_from_arx::<2>(&[1.0, 0.0], &[0.01, 0.0], 3, 0.0).unwrap();
        let ss: kalman::StateSpace<6, 2> = kalman::series(&flow, &tank).unwrap();
        let q = SMatrix::<f64, 6, 6>::identity() * 1e-4;
        let r = SMatrix::<f64, 2, 2>::identity() * 0.01;
        let mut kf = kalman::KalmanDesign::from_state_space(ss, q, r)
            .unwrap()
            .design()
            .unwrap();
        let t = Instant::now();
        let mut acc = 0.0;
        for k in 0..N_STEPS {
            let y = SVector::<f64, 2>::new((k % 7) as f64, (k % 5) as f64);
            acc += kf.step(black_box(1.0), black_box(&y)).unwrap().nis;
        }
        black_box(acc);
        let kf_ns = report("KalmanFilter<6,2>::step", t);

        let mut rls = rls::Rls::new([0.9, 0.1, 0.0, 0.0], [1.0; 4], 0.999, 100.0).unwrap();
        let t = Instant::now();
        for k in 0..N_STEPS {
            let x = (k % 11) as f64;
            acc += rls.update(black_box(&[x, 1.0 - x, x * 0.5, 1.0]), black_box(x));
        }
        black_box(acc);
        let rls_ns = report("Rls<4>::update", t);

        let mut ekf = ekf::LeakEkf::new(ekf::EkfParams::default(), 30.0, 15.0).unwrap();
        let t = Instant::now();
        for k in 0..N_STEPS {
            let n = (k % 13) as f64 * 0.01;
            acc += ekf
                .step(black_box(42.9 + n), black_box(30.0 + n), black_box(15.0))
                .area_cm2;
        }
        black_box(acc);
        let ekf_ns = report("LeakEkf::step", t);

        let mut cusum = detect::Cusum::new(0.5, 8.0).unwrap();
        let t = Instant::now();
        for k in 0..N_STEPS {
            acc += cusum.update(black_box((k % 3) as f64 - 1.0)).statistic;
        }
        black_box(acc);
        let cusum_ns = report("Cusum::update", t);

        let mut lrt = detect::LrtDetector::new(100, 1e-4, 5).unwrap();
        let t = Instant::now();
        for k in 0..N_STEPS {
            acc += lrt.update(black_box((k % 3) as f64 - 1.0)).statistic;
        }
        black_box(acc);
        let lrt_ns = report("LrtDetector::update (N = 100)", t);

        for (name, ns) in [
            ("kf", kf_ns),
            ("rls", rls_ns),
            ("ekf", ekf_ns),
            ("cusum", cusum_ns),
            ("lrt", lrt_ns),
        ] {
            assert!(ns < 1000.0, "{name}: {ns} ns per update");
        }
    }
}
