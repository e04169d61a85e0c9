use afc_config::Config;
use afc_sim::*;
fn main() {
    for p in std::env::args().skip(1) {
        let cfg = Config::load(&p).unwrap_or_else(|e| panic!("{e}"));
        let mut sim = Simulation::new(&cfg);
        let mut b = summary_builder(&cfg);
        let t0 = std::time::Instant::now();
        sim.run(|r| b.push(r.k, r.out.e, r.out.u, r.out.d_hat, r.out.w_norm), 1 << 40, |_, _| {});
        let s = b.finish(t0.elapsed().as_secs_f64());
        println!("{:40} after {:.5} tail {:.5} final {:.6} maxu {:.2} tv {:.1} D {:.3} w {:.3} wall {:.4}", cfg.name(), s.max_abs_e_after_transient, s.max_abs_e_tail, s.final_abs_e, s.max_abs_u, s.chattering_tv_per_s, s.final_d_hat, s.w_hat_norm, s.wall_s);
    }
}
