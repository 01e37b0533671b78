//! `cstrctl`: the command line. Parses arguments, sets up logging and calls the library.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use cstrctl::report;
use cstrctl::scenario::Scenario;
use cstrctl::sim;

#[derive(Parser)]
#[command(
    name = "cstrctl",
    version,
    about = "Soft real-time nonlinear stochastic control of a CSTR"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a scenario in process, in simulated time (no sockets), and write its outputs.
    Sim {
        /// A built-in scenario (paper-estimation, paper-parameter, paper-control) or a file.
        #[arg(long, default_value = "paper-control")]
        scenario: String,
        /// Output directory for summary.json, trajectory-CASE.csv and the SVG figures.
        #[arg(long, default_value = "out/sim")]
        out: PathBuf,
        /// Override every case's noise seed.
        #[arg(long)]
        seed: Option<u64>,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cstrctl: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Sim { scenario, out, seed } => {
            let mut s = Scenario::load(&scenario)?;
            if let Some(seed) = seed {
                s.cases.iter_mut().for_each(|c| c.seed = seed);
            }
            let runs = s.cases.iter().map(sim::run_case).collect::<Result<Vec<_>, _>>()?;
            report::write_sim_outputs(&out, &s.name, &s.description, &runs)
                .with_context(|| format!("writing outputs of {}", s.name))?;
            print!("{}", report::table(&runs.iter().map(|r| &r.summary).collect::<Vec<_>>()));
            println!("outputs in {}", out.display());
            Ok(())
        }
    }
}
