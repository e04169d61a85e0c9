//! `afc`: the AFCMAC control stack's command-line tool. This file is glue: argument parsing and
//! dispatch; the work is done in the library crates.

mod check;
mod progress;
mod reproduce;
mod sim;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "afc", version, about = "Adaptive fuzzy CMAC control: design, simulation and real-time control")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Validate a configuration and print the design: F, P, lambda_min(Q)/lambda_max(P) and
    /// Theorem 2's condition.
    Check {
        /// The configuration file (TOML).
        config: PathBuf,
    },
    /// Run the closed loop in one process (deterministic) and write the trajectory, a summary
    /// and plots.
    Sim {
        config: PathBuf,
        /// Output directory [default: `out/CONFIG-NAME`].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the summary as JSON on stdout.
        #[arg(long)]
        json: bool,
        /// Skip the PNG plots.
        #[arg(long)]
        no_plots: bool,
    },
    /// Reproduce the paper: run its setups (configs/ex*.toml unless configs are named), write
    /// each run's files and print the table of the paper's numbers against ours.
    Reproduce {
        configs: Vec<PathBuf>,
        /// Output directory, one subdirectory per run.
        #[arg(long, default_value = "out")]
        out: PathBuf,
        /// Skip the PNG plots.
        #[arg(long)]
        no_plots: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Check { config } => check::run(&config),
        Command::Sim { config, out, json, no_plots } => sim::run(&config, out, json, !no_plots),
        Command::Reproduce { configs, out, no_plots } => reproduce::run(configs, &out, !no_plots),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("afc: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
