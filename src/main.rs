//! `cstrctl`: the command line. Parses arguments, sets up logging and calls the library.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use cstrctl::hil;
use cstrctl::offline::scenario::Scenario;
use cstrctl::offline::{report, sim, sweep};
use cstrctl::runtime::controller::{ControllerSetup, Event};
use cstrctl::runtime::net;
use cstrctl::runtime::plant::{PlantConfig, PlantSetup};
use cstrctl::runtime::service::{LogSpec, LogTarget};

/// Counts allocations per thread: the controller reports its real-time thread's (zero).
#[global_allocator]
static ALLOC: cstrctl::runtime::alloc_count::CountingAllocator =
    cstrctl::runtime::alloc_count::CountingAllocator;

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
    /// Run a scenario over many noise seeds and report the distribution of its figures
    /// (failures, ISE, ISE against the deterministic case of the same seed).
    Sweep {
        /// A built-in scenario or a file, as for `sim`.
        #[arg(long, default_value = "paper-control")]
        scenario: String,
        /// Seeds, `A..B` inclusive (or one seed).
        #[arg(long, default_value = "1..40")]
        seeds: String,
        /// Where sweep.json goes.
        #[arg(long, default_value = "out/sweep")]
        out: PathBuf,
        /// Threads (default: the CPUs available).
        #[arg(long)]
        threads: Option<usize>,
        /// Run every case with the `filter` of this controller config instead of its own
        /// (e.g. config/controller.json: the shipped settings on the paper's scenario).
        #[arg(long)]
        filter_from: Option<PathBuf>,
        /// Print the law's trade-off table (ε, dwell, rate limit against ISE, switches and
        /// settling; Markdown, as in docs/CONTROL.md) instead of the estimator's.
        #[arg(long)]
        law: bool,
    },
    /// Run the plant simulator (the true CSTR behind a UDP socket).
    Plant {
        /// Plant configuration (JSON; see docs/CONFIG.md).
        #[arg(long)]
        config: PathBuf,
    },
    /// Run the controller daemon (filter + control law on a real-time loop).
    Controller {
        /// Controller configuration (JSON; see docs/CONFIG.md).
        #[arg(long)]
        config: PathBuf,
    },
    /// Validate a configuration file and print the effective configuration (defaults filled
    /// in). Errors name the field, the value and the allowed range.
    CheckConfig {
        /// The file.
        file: PathBuf,
        /// What it is (default: guessed from its fields).
        #[arg(long, value_enum)]
        kind: Option<ConfigKind>,
    },
    /// Hardware-in-the-loop: plant and controller as two processes on 127.0.0.1. With no
    /// arguments, shipped-law's filtered case: paper-control's filtered loop with the law of
    /// the shipped configs (docs/CONTROL.md).
    Hil {
        /// A built-in scenario or a file (default: shipped-law, case filtered).
        #[arg(long)]
        scenario: Option<String>,
        /// Run only these cases (repeatable; default: all, or "filtered" without --scenario).
        #[arg(long = "case")]
        cases: Vec<String>,
        /// Output directory.
        #[arg(long, default_value = "out/hil")]
        out: PathBuf,
        /// Override every case's time scale (plant seconds per wall second).
        #[arg(long)]
        time_scale: Option<f64>,
        /// Run the controller loop under SCHED_FIFO at this priority.
        #[arg(long)]
        fifo_priority: Option<i32>,
    },
    /// Replay a flight recording (`recorder` in the controller config) through a fresh
    /// controller core at the recorded times and check every command bit for bit; exits
    /// non-zero at the first that differs, or at a bad or truncated record.
    Replay {
        /// Recording files, or a directory (its newest run). A file brings the later files of
        /// its run beside it.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Also replay the samples through this controller config and report the difference
        /// (open loop: the plant did not see those commands; its filter integrates the
        /// recorded ones).
        #[arg(long)]
        config: Option<PathBuf>,
        /// The HMAC key the recording was made with (default: the recorded `key_file`).
        #[arg(long)]
        key: Option<PathBuf>,
    },
    /// Ask a running controller through its control socket (docs/OPERATING.md): its status,
    /// a new set point, manual U and back to auto, a filter restart, an acknowledgement.
    /// Exits 0 when done, 1 with the controller's reason when refused, 3 when it cannot be
    /// reached.
    Ctl {
        /// The control socket (default: the shipped unit's,
        /// /run/cstrctl-controller/control.sock, or a controller's run by hand,
        /// $XDG_RUNTIME_DIR/cstrctl/control-PORT.sock or else out/control-PORT.sock).
        /// With both, or several by hand, this picks one.
        #[arg(long, conflicts_with = "instance", global = true)]
        socket: Option<PathBuf>,
        /// The controller instance NAME (cstrctl-controller@NAME): its socket
        /// /run/cstrctl-controller@NAME/control.sock.
        #[arg(long, global = true)]
        instance: Option<String>,
        /// Print the controller's reply as JSON (one line) instead of for a person.
        #[arg(long, global = true)]
        json: bool,
        #[command(subcommand)]
        command: CtlCommand,
    },
    /// Draw a daemon run: from a recording (replayed for the estimates) or a telemetry CSV.
    Plot {
        /// A recording file or directory, or a telemetry CSV (`.csv`).
        input: PathBuf,
        /// Output directory for control.svg, estimator.svg and timing.svg.
        #[arg(long, default_value = "out/plot")]
        out: PathBuf,
        /// For a telemetry CSV: the run's controller config (bounds, set point, gate).
        #[arg(long)]
        config: Option<PathBuf>,
        /// For a recording made with an HMAC key: the key file.
        #[arg(long)]
        key: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum CtlCommand {
    /// One screen: mode, T measured, T̂, ĉ, U, β, set point and ramp, the filter's health,
    /// deadline misses, samples, uptime, recorder.
    Status {
        /// Refresh every SECONDS (default 2) until interrupted.
        #[arg(long, value_name = "SECONDS", num_args = 0..=1, default_missing_value = "2")]
        watch: Option<f64>,
    },
    /// A new desired temperature T^d, K; the controller derives c^d and U^d from the model and
    /// refuses a set point it cannot hold, with the range it can.
    Setpoint {
        /// T^d, K.
        #[arg(allow_hyphen_values = true, value_parser = finite)]
        temperature_k: f64,
        /// Move the set point at this rate, K per minute (default: a step).
        #[arg(long, value_name = "K_PER_MIN", allow_hyphen_values = true, value_parser = finite)]
        ramp: Option<f64>,
    },
    /// Hold U at this value, cal/(cm² s K) (inside the configured bounds); the filter keeps
    /// estimating with it.
    Manual {
        /// U, cal/(cm² s K).
        #[arg(allow_hyphen_values = true, value_parser = finite)]
        u: f64,
    },
    /// Back to the law, bumpless (from the U in force).
    Auto,
    /// Restart the estimator from P(0) around the current estimate.
    ResetFilter,
    /// Acknowledge the alarms.
    Ack,
}

/// A number on `cstrctl ctl`'s command line: finite (NaN and infinities went to the
/// controller as JSON null, refused as malformed); a negative one is a value too, for the
/// controller's bounds to answer.
fn finite(s: &str) -> Result<f64, String> {
    let x: f64 = s.trim().parse().map_err(|_| format!("{s:?} is not a number"))?;
    if x.is_finite() { Ok(x) } else { Err(format!("{s} is not a finite number")) }
}

fn main() -> ExitCode {
    run(Cli::parse())
}

/// Run the command; its exit code: failure on an error (printed, and logged when logging
/// goes to the journal) and on a replay that differs from its recording.
fn run(cli: Cli) -> ExitCode {
    match command(cli.command) {
        Ok(code) => code,
        Err(e) => {
            if cstrctl::runtime::service::logging_to_journal() {
                tracing::error!(error = format!("{e:#}"), "exiting on error");
            }
            eprintln!("cstrctl: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum ConfigKind {
    Controller,
    Plant,
    Scenario,
}

/// A scenario has `cases`; a plant config names its `controller`; else a controller config.
fn guess_kind(text: &str) -> ConfigKind {
    let v: serde_json::Value = serde_json::from_str(text).unwrap_or_default();
    if v.get("cases").is_some() {
        ConfigKind::Scenario
    } else if v.get("controller").is_some() || v.get("time_scale").is_some() {
        ConfigKind::Plant
    } else {
        ConfigKind::Controller
    }
}

fn stderr_logging() -> Result<cstrctl::runtime::service::LogHandle> {
    let spec = LogSpec { level: "info".into(), target: LogTarget::Stderr };
    cstrctl::runtime::service::init_logging(&spec)
}

/// `A..B` (inclusive) or `N`.
fn parse_seeds(s: &str) -> Result<std::ops::RangeInclusive<u64>> {
    let bad =
        || anyhow::anyhow!("--seeds {s:?}: expected A..B with 0 ≤ A ≤ B (inclusive), or one seed");
    let (a, b) = match s.split_once("..") {
        Some((a, b)) => (a.trim(), b.trim().trim_start_matches('=')),
        None => (s.trim(), s.trim()),
    };
    let (a, b): (u64, u64) = (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
    if a > b {
        return Err(bad());
    }
    Ok(a..=b)
}

/// The timing faults a real-process test asks of the controller daemon, from the environment
/// variable `TestHooks::ENV` (JSON); None when it is unset or empty, as in production.
fn test_hooks() -> Result<Option<cstrctl::core::faults::TestHooks>> {
    use cstrctl::core::faults::TestHooks;
    match std::env::var(TestHooks::ENV) {
        Ok(v) if !v.trim().is_empty() => serde_json::from_str(&v)
            .map(Some)
            .with_context(|| format!("{}={v}: not a test hooks object", TestHooks::ENV)),
        _ => Ok(None),
    }
}

fn command(command: Command) -> Result<ExitCode> {
    match command {
        Command::Sim { scenario, out, seed } => {
            stderr_logging()?;
            let mut s = Scenario::load(&scenario)?;
            if let Some(seed) = seed {
                s.cases.iter_mut().for_each(|c| c.seed = seed);
            }
            let runs = s.cases.iter().map(sim::run_case).collect::<Result<Vec<_>, _>>()?;
            report::write_sim_outputs(&out, &s.name, &s.description, &runs)
                .with_context(|| format!("writing outputs of {}", s.name))?;
            print!("{}", report::table(&runs.iter().map(|r| &r.summary).collect::<Vec<_>>()));
            println!("outputs in {}", out.display());
        }
        Command::Sweep { scenario, seeds, out, threads, filter_from, law } => {
            let mut s = Scenario::load(&scenario)?;
            if let Some(file) = filter_from {
                let filter = ControllerSetup::load(&file)?.into_config().filter;
                s.cases.iter_mut().for_each(|c| c.filter = filter.clone());
            }
            let range = parse_seeds(&seeds)?;
            let threads = threads.unwrap_or_else(|| {
                std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
            });
            let w = sweep::run(&s, range, threads)?;
            let path = sweep::write(&out, &w)?;
            print!("{}", if law { sweep::law_table(&w) } else { sweep::table(&w) });
            println!("written to {}", path.display());
        }
        Command::Plant { config } => {
            let setup = PlantSetup::load(&config)?;
            let cfg = setup.config();
            cstrctl::runtime::os::raise_open_files_limit();
            cstrctl::runtime::service::init_logging(&cfg.log)?;
            let socket = net::open_udp(cfg.listen, 1 << 20)?;
            let stop = Arc::new(AtomicBool::new(false));
            // See `controller_signals` for why signal-hook serves both daemons.
            for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
                signal_hook::flag::register(sig, stop.clone())
                    .context("installing signal handlers")?;
            }
            // Bound before the plant starts: an address in use stops the start.
            let publish = match cstrctl::runtime::http::bind(&cfg.http)? {
                Some(bound) => {
                    let (tx, rx) = cstrctl::runtime::plant::publisher();
                    plant_http(bound, cstrctl::runtime::http::Router::plant(rx, cfg.clone()))?;
                    Some(tx)
                }
                None => None,
            };
            cstrctl::runtime::plant::run(&setup, socket, stop, publish)?;
        }
        Command::Controller { config } => {
            let setup = ControllerSetup::load(&config)?;
            let cfg = setup.config();
            let hooks = test_hooks()?;
            cstrctl::runtime::os::raise_open_files_limit();
            let log = cstrctl::runtime::service::init_logging(&cfg.log)?;
            let socket = net::open_udp(cfg.listen, cfg.socket_rcvbuf_bytes)?;
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .context("cannot start the tokio runtime")?;
            let rx = controller_signals(config)?;
            let (publisher, published) = cstrctl::runtime::controller::Publisher::new();
            if let Some(bound) = cstrctl::runtime::http::bind(&cfg.http)? {
                let router = cstrctl::runtime::http::Router::controller(published, setup.clone());
                // Ends with the runtime, after the controller has stopped.
                runtime.spawn(cstrctl::runtime::http::serve(bound, Arc::new(router)));
            }
            runtime.block_on(cstrctl::runtime::controller::run(
                setup, socket, rx, log, hooks, publisher,
            ))?;
        }
        Command::CheckConfig { file, kind } => {
            // The daemons' wording for a file they cannot read (`ConfigError::Io`).
            let text = cstrctl::runtime::files::read_file(&file)?;
            let kind = kind.unwrap_or_else(|| guess_kind(&text));
            let name = file.display().to_string();
            // Through the same path as the daemons' start-up (and the controller's SIGHUP).
            let effective = match kind {
                ConfigKind::Controller => {
                    serde_json::to_string_pretty(ControllerSetup::load(&file)?.config())?
                }
                ConfigKind::Plant => serde_json::to_string_pretty(&PlantConfig::load(&file)?)?,
                ConfigKind::Scenario => {
                    let s = Scenario::parse(&name, &text)?;
                    serde_json::to_string_pretty(&serde_json::json!({
                        "name": s.name, "description": s.description, "cases": s.cases,
                    }))?
                }
            };
            println!("{effective}");
            eprintln!("{name}: valid {kind:?} configuration (effective values above)");
        }
        Command::Hil { scenario, cases, out, time_scale, fifo_priority } => {
            stderr_logging()?;
            let s = hil::Selection { scenario, cases, time_scale, fifo_priority }.scenario()?;
            let exe = std::env::current_exe().context("cannot find this executable")?;
            let (results, path) = hil::run(&exe, &s, &out)?;
            print!("{}", hil::table(&results));
            println!("summary in {}", path.display());
        }
        Command::Replay { files, config, key } => {
            let (text, ok) =
                cstrctl::offline::replay::run(&files, key.as_deref(), config.as_deref())?;
            print!("{text}");
            if !ok {
                return Ok(ExitCode::FAILURE);
            }
        }
        Command::Ctl { socket, instance, json, command } => {
            use cstrctl::runtime::controller::ctl::{self, WireRequest};
            let path = match (socket, instance) {
                (Some(p), _) => p,
                (None, Some(name)) => ctl::unit_runtime_dir(Some(&name)).join(ctl::SOCKET_NAME),
                (None, None) => match ctl::default_socket() {
                    Ok(p) => p,
                    Err(e) => {
                        eprintln!("cstrctl ctl: {e}");
                        return Ok(ExitCode::from(ctl::EXIT_UNREACHABLE));
                    }
                },
            };
            let (req, watch) = match command {
                CtlCommand::Status { watch } => (WireRequest::Status, watch),
                CtlCommand::Setpoint { temperature_k, ramp } => {
                    (WireRequest::Setpoint { temperature_k, ramp_k_per_min: ramp }, None)
                }
                CtlCommand::Manual { u } => (WireRequest::Manual { u_cal_cm2_s_k: u }, None),
                CtlCommand::Auto => (WireRequest::Auto, None),
                CtlCommand::ResetFilter => (WireRequest::ResetFilter, None),
                CtlCommand::Ack => (WireRequest::Ack, None),
            };
            return Ok(ExitCode::from(ctl::run_client(&path, req, json, watch)));
        }
        Command::Plot { input, out, config, key } => {
            let (files, note) =
                cstrctl::offline::run_plot::run(&input, &out, config.as_deref(), key.as_deref())?;
            println!("{note}");
            for f in files {
                println!("wrote {}", f.display());
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Serve the plant's HTTP endpoint on a thread of its own with a tokio runtime of its own: the
/// plant's loop is synchronous and must not wait for a client.
fn plant_http(
    bound: cstrctl::runtime::http::Bound,
    router: cstrctl::runtime::http::Router,
) -> Result<()> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the tokio runtime of the HTTP endpoint")?;
    std::thread::Builder::new()
        .name("cstrctl-http".into())
        .spawn(move || runtime.block_on(cstrctl::runtime::http::serve(bound, Arc::new(router))))
        .context("cannot start the HTTP endpoint's thread")?;
    Ok(())
}

/// The controller's signals as daemon events, from a thread of their own: SIGTERM and SIGINT
/// stop it, SIGHUP re-reads `config`.
///
/// One signal mechanism serves both daemons: signal-hook. The plant's loop is synchronous and
/// polls a flag that signal-hook sets; tokio's signals would need a runtime in the plant for
/// the signals alone (and are built on signal-hook's registry anyway). The controller's
/// events go from signal-hook's iterator into the channel its tokio side selects on.
///
/// The file is read off this thread (`reload_reader`): a read that hangs can never keep a
/// SIGTERM waiting.
fn controller_signals(config: PathBuf) -> Result<tokio::sync::mpsc::Receiver<Event>> {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let mut signals = signal_hook::iterator::Signals::new([SIGTERM, SIGINT, SIGHUP])
        .context("installing signal handlers")?;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let reload = reload_reader(config.clone(), tx.clone())?;
    std::thread::Builder::new()
        .name("cstrctl-signals".into())
        .spawn(move || {
            for sig in signals.forever() {
                let ev = match sig {
                    SIGHUP => {
                        tracing::info!(config = %config.display(), "SIGHUP: re-reading the configuration");
                        if reload.try_send(()).is_err() {
                            tracing::warn!("SIGHUP: the previous reload is still being read; this one is folded into it");
                        }
                        continue;
                    }
                    SIGTERM => {
                        tracing::info!("SIGTERM: shutting down");
                        Event::Shutdown
                    }
                    _ => {
                        tracing::info!("SIGINT: shutting down");
                        Event::Shutdown
                    }
                };
                let last = matches!(ev, Event::Shutdown);
                if tx.blocking_send(ev).is_err() || last {
                    break;
                }
            }
        })
        .context("cannot start the signal thread")?;
    Ok(rx)
}

/// How long a reload's read of the configuration may take before it is given up.
const RELOAD_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(5);

/// The thread that reads `config` for each SIGHUP (a request on the returned sender; one may
/// wait while another is read) and hands the result to the daemon as an `Event::Reload`. Each
/// read runs on a thread of its own and is given up after `RELOAD_TIMEOUT` (a hung file
/// system); the next waits until that read has ended, so a stuck file costs one thread.
fn reload_reader(
    config: PathBuf,
    tx: tokio::sync::mpsc::Sender<Event>,
) -> Result<std::sync::mpsc::SyncSender<()>> {
    let (req_tx, req_rx) = std::sync::mpsc::sync_channel::<()>(1);
    std::thread::Builder::new()
        .name("cstrctl-reload".into())
        .spawn(move || {
            while req_rx.recv().is_ok() {
                let (done_tx, done_rx) = std::sync::mpsc::channel();
                let path = config.clone();
                let spawned = std::thread::Builder::new()
                    .name("cstrctl-reload-read".into())
                    .spawn(move || drop(done_tx.send(ControllerSetup::load(&path))));
                let io_error = |cause| cstrctl::core::config::ConfigError::Io {
                    file: config.display().to_string(),
                    cause,
                };
                let (result, stuck) = match spawned {
                    Err(e) => (Err(io_error(e)), false),
                    Ok(_) => match done_rx.recv_timeout(RELOAD_TIMEOUT) {
                        Ok(r) => (r, false),
                        Err(_) => {
                            let e = std::io::Error::new(
                                std::io::ErrorKind::TimedOut,
                                format!("not read within {} s", RELOAD_TIMEOUT.as_secs()),
                            );
                            (Err(io_error(e)), true)
                        }
                    },
                };
                if tx.blocking_send(Event::Reload(Box::new(result))).is_err() {
                    break;
                }
                if stuck {
                    let _ = done_rx.recv();
                }
            }
        })
        .context("cannot start the reload thread")?;
    Ok(req_tx)
}
