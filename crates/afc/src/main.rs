//! `afc`: the AFCMAC control stack's command-line tool. This file is glue: argument parsing and
//! dispatch; the work is done in the library crates.

mod check;
mod progress;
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
        /// Output directory [default: out/<config name>].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the summary as JSON on stdout.
        #[arg(long)]
        json: bool,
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
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("afc: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
