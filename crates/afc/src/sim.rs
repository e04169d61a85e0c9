//! `afc sim CONFIG`: the closed loop in one process, then the trajectory, the summary and the
//! plots written to the output directory.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use afc_config::Config;
use afc_plot::{COLORS, Panel, Series};
use afc_sim::{Record, Simulation, Summary, summary_builder};
use afcmac::WEIGHTS;
use anyhow::{Context, Result};

use crate::progress::Progress;

pub fn run(path: &Path, out: Option<PathBuf>, json: bool, plots: bool) -> Result<()> {
    let cfg = Config::load(path)?;
    for w in &cfg.warnings {
        eprintln!("afc: warning: {}: {w}", cfg.path.display());
    }
    let dir = out.unwrap_or_else(|| PathBuf::from("out").join(cfg.name()));
    let (summary, text) = simulate_and_write(&cfg, &dir, plots)?;
    if json {
        println!("{text}");
    } else {
        print_summary(&cfg, &summary, &dir);
    }
    Ok(())
}

/// Runs `cfg` and writes trajectory.csv, summary.json and (if `plots`) the PNGs into `dir`.
/// Returns the summary and its JSON text.
pub fn simulate_and_write(cfg: &Config, dir: &Path, plots: bool) -> Result<(Summary, String)> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let (records, summary) = simulate(cfg);
    write_trajectory(&dir.join("trajectory.csv"), &records)?;
    let mut doc = serde_json::to_value(summary)?;
    doc["config"] = serde_json::Value::String(cfg.path.display().to_string());
    let text = serde_json::to_string_pretty(&doc)?;
    std::fs::write(dir.join("summary.json"), format!("{text}\n")).context("writing summary.json")?;
    if plots && let Err(e) = draw(dir, cfg, &records) {
        eprintln!("afc: warning: plots not written: {e}");
    }
    Ok((summary, text))
}

/// Runs the whole closed loop, keeping every sample. `wall_s` covers the loop alone.
pub fn simulate(cfg: &Config) -> (Vec<Record>, Summary) {
    let mut sim = Simulation::new(cfg);
    let mut records = Vec::with_capacity(cfg.run.steps as usize);
    let mut summary = summary_builder(cfg);
    let mut progress = Progress::new(format!("sim {}", cfg.name()));
    let start = Instant::now();
    sim.run(
        |r| {
            summary.push(r.k, r.out.e, r.out.u, r.out.d_hat, r.out.w_norm);
            records.push(*r);
        },
        4096,
        |done, total| progress.update(done, total),
    );
    let wall = start.elapsed().as_secs_f64();
    progress.finish();
    (records, summary.finish(wall))
}

fn write_trajectory(path: &Path, records: &[Record]) -> Result<()> {
    let f = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = BufWriter::with_capacity(1 << 20, f);
    write!(w, "t,y,yd,e,u,u_applied,u_fcmac,u_r,d_hat,w_hat_norm,e_s,s1,s2,flags")?;
    for j in 1..=WEIGHTS {
        write!(w, ",w{j}")?;
    }
    writeln!(w)?;
    for r in records {
        let o = &r.out;
        write!(
            w,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.t, r.y, r.yd, o.e, o.u, r.u_applied, o.u_fcmac, o.u_r, o.d_hat, o.w_norm, o.e_s, o.s1, o.s2, o.flags
        )?;
        for v in &r.w {
            write!(w, ",{v}")?;
        }
        writeln!(w)?;
    }
    w.flush().with_context(|| format!("writing {}", path.display()))
}

fn draw(dir: &Path, cfg: &Config, records: &[Record]) -> Result<()> {
    let name = cfg.name();
    let t: Vec<f64> = records.iter().map(|r| r.t).collect();
    let col = |f: fn(&Record) -> f64| -> Vec<f64> { records.iter().map(f).collect() };
    let (y, yd, e, u) = (col(|r| r.y), col(|r| r.yd), col(|r| r.out.e), col(|r| r.out.u));
    let (uf, ur, dh) = (col(|r| r.out.u_fcmac), col(|r| r.out.u_r), col(|r| r.out.d_hat));
    afc_plot::draw_panels(
        &dir.join("response.png"),
        1000,
        450,
        1,
        &[panel(
            format!("{name}: tracking response"),
            "y, yd",
            vec![
                Series { label: "y (response)", x: &t, y: &y, color: COLORS[0] },
                Series { label: "yd (desired)", x: &t, y: &yd, color: COLORS[1] },
            ],
            false,
        )],
    )?;
    afc_plot::draw_panels(
        &dir.join("error.png"),
        1000,
        450,
        1,
        &[panel(
            format!("{name}: tracking error e = y - yd"),
            "e",
            vec![Series { label: "e", x: &t, y: &e, color: COLORS[0] }],
            true,
        )],
    )?;
    afc_plot::draw_panels(
        &dir.join("control.png"),
        1000,
        900,
        1,
        &[
            panel(
                format!("{name}: control input u = u_FCMAC + u_r"),
                "u",
                vec![Series { label: "u", x: &t, y: &u, color: COLORS[0] }],
                true,
            ),
            panel(
                "u_FCMAC".into(),
                "u_FCMAC",
                vec![Series { label: "u_FCMAC", x: &t, y: &uf, color: COLORS[2] }],
                true,
            ),
            panel(
                "u_r (compensation)".into(),
                "u_r",
                vec![Series { label: "u_r", x: &t, y: &ur, color: COLORS[3] }],
                true,
            ),
        ],
    )?;
    afc_plot::draw_panels(
        &dir.join("d_hat.png"),
        1000,
        450,
        1,
        &[panel(
            format!("{name}: approximation error bound D_hat"),
            "D_hat",
            vec![Series { label: "D_hat", x: &t, y: &dh, color: COLORS[4] }],
            false,
        )],
    )?;
    let weights: Vec<Vec<f64>> = (0..WEIGHTS).map(|j| records.iter().map(|r| r.w[j]).collect()).collect();
    let panels: Vec<Panel> = weights
        .iter()
        .enumerate()
        .map(|(j, w)| {
            panel(format!("w_hat {}", j + 1), "", vec![Series { label: "w", x: &t, y: w, color: COLORS[0] }], true)
        })
        .collect();
    afc_plot::draw_panels(&dir.join("weights.png"), 1200, 800, 4, &panels)?;
    Ok(())
}

fn panel<'a>(title: String, y_label: &'a str, series: Vec<Series<'a>>, zero_line: bool) -> Panel<'a> {
    Panel { title, x_label: "time, s", y_label, series, zero_line }
}

fn print_summary(cfg: &Config, s: &Summary, dir: &Path) {
    println!("{}: {} samples in {:.2} ms", cfg.name(), s.steps, s.wall_s * 1e3);
    println!("  max |e| after transient (t >= {:.3} s): {:.6}", s.transient_end_s, s.max_abs_e_after_transient);
    println!("  max |e| over the tail (t >= {:.3} s):    {:.6}", s.tail_start_s, s.max_abs_e_tail);
    println!("  max |e| over the run:                 {:.6}", s.max_abs_e);
    println!("  final |e|:                            {:.6}", s.final_abs_e);
    println!("  max |u|:                              {:.4}", s.max_abs_u);
    println!("  chattering (TV of u per s, tail):     {:.3}", s.chattering_tv_per_s);
    println!("  final D_hat: {:.4}, |w_hat|: {:.4}", s.final_d_hat, s.w_hat_norm);
    println!("  written to {}", dir.display());
}
