//! The command line: clap's types, parsed once, and the call of the library for each
//! command.

use crate::{compare, pipeline, query, report, store, sweep};
use clap::{CommandFactory, Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "coordinator",
    version,
    about = "groundlab: sweeps of grounded-language training runs",
    after_help = EXIT_STATUS
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// What the exit status means (shown under `--help`; the README says the same).
pub const EXIT_STATUS: &str = "Exit status:
  0    success; for a sweep: every job has a result (`completed`, `collapsed` and `failed`
       are results: the model trained and was evaluated)
  1    an error: bad input (named by file, key or flag), a database or worker failure
  3    the sweep ran to its end but some jobs ended in `error` (no result: a bad device,
       the crash limit, a timeout); running the same command again retries them
  130  interrupted (Ctrl-C); running the same command again resumes";

#[derive(clap::Args, Debug, Clone)]
pub struct DbArg {
    /// The results database (SQLite).
    #[arg(long, env = "GROUNDLAB_DB", default_value = "groundlab.db")]
    pub db: PathBuf,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run (or resume) the sweep a grid file describes (without one, the built-in quick grid),
    /// print its results table and write its report.
    #[command(after_help = EXIT_STATUS)]
    Sweep(Box<sweep::SweepArgs>),
    /// Ingest the results that Slurm array tasks wrote (sweeps run with `--backend slurm
    /// --no-wait`) and end the submissions whose tasks are over.
    #[command(after_help = EXIT_STATUS)]
    Sync(sweep::SyncArgs),
    /// Job counts per status, running jobs, and the errors.
    Status {
        #[command(flatten)]
        db: DbArg,
        #[command(flatten)]
        sweep: query::SweepArg,
    },
    /// Mean ± sd (n) of the final-evaluation F1 per group.
    Results(ResultsArgs),
    /// Welch's t-test of two groups of runs on one category and test set, with Hedges' g
    /// and the 95 % interval of the difference.
    Compare(compare::CompareArgs),
    /// report.md and a self-contained report.html: figures, tables, tests.
    Report(report::ReportArgs),
    /// Write one table of the store as CSV or JSON.
    Export {
        #[command(flatten)]
        db: DbArg,
        #[command(flatten)]
        sweep: query::SweepArg,
        /// Which table.
        #[arg(long, value_enum, default_value_t = query::ExportWhat::Jobs)]
        what: query::ExportWhat,
        /// CSV (one header line) or JSON (an array of records).
        #[arg(long, value_enum, default_value_t = query::ExportFormat::Csv)]
        format: query::ExportFormat,
        /// Write here (atomically) instead of to stdout.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Bring a database written by an older groundlab up to this one's schema (the read-only
    /// commands refuse an older one; a sweep or sync of it upgrades it too).
    Upgrade {
        #[command(flatten)]
        db: DbArg,
    },
    /// Print the shell completion script for SHELL, e.g. `coordinator completions bash >
    /// ~/.local/share/bash-completion/completions/coordinator`.
    Completions {
        #[arg(value_enum)]
        shell: clap_complete::Shell,
    },
}

#[derive(clap::Args, Debug)]
pub struct ResultsArgs {
    #[command(flatten)]
    pub db: DbArg,
    #[command(flatten)]
    pub sweep: query::SweepArg,
    /// Only this split (`random`, `systematic`).
    #[arg(long)]
    pub split: Option<String>,
    /// Only this test set (`random`, `1`…`5`, `obs`, `hard_…`).
    #[arg(long)]
    pub test_set: Option<String>,
    /// Comma-separated keys: arch, hidden, layers, heads, lr, split, test_set, category,
    /// seed_slot, condition, status.
    #[arg(long, default_value = "arch,test_set,category")]
    pub group_by: String,
    /// A table to read, or CSV / JSON (long: one row per group) for other tools.
    #[arg(long, value_enum, default_value_t = query::Format::Table)]
    pub format: query::Format,
}

pub fn parse_group_by(s: &str) -> anyhow::Result<Vec<String>> {
    let keys: Vec<String> = s
        .split(',')
        .map(|k| k.trim().to_string())
        .filter(|k| !k.is_empty())
        .collect();
    for k in &keys {
        if !query::GROUP_KEYS.contains(&k.as_str()) {
            anyhow::bail!(
                "--group-by: unknown key `{k}` (expected some of {})",
                query::GROUP_KEYS.join(", ")
            );
        }
    }
    if keys.is_empty() {
        anyhow::bail!("--group-by: give at least one key");
    }
    Ok(keys)
}

/// Writes the report of each sweep that finishes into `<dir>/<sweep>` and says where on
/// stderr. The results are stored whatever happens here: a report that cannot be written
/// (no results yet, a read-only directory) is a warning, not a failed sweep or sync.
struct Reports {
    db: DbArg,
    dir: PathBuf,
    enabled: bool,
}

impl sweep::AfterSweep for Reports {
    async fn finished(&mut self, name: &str) {
        if !self.enabled {
            return;
        }
        let report = report::ReportArgs {
            db: self.db.clone(),
            sweep: query::SweepArg {
                sweep: Some(name.to_string()),
            },
            out: Some(self.dir.join(name)),
            alpha: 0.05,
        };
        match report::run(&report).await {
            Ok(wrote) => eprint!("report: {wrote}"),
            Err(e) => eprintln!("warning: no report for sweep {name}: {e:#}"),
        }
    }
}

/// Runs one command of the command line.
pub async fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Sweep(a) => {
            let mut reports = Reports {
                db: a.db.clone(),
                dir: a.report_dir.clone(),
                enabled: !a.no_report,
            };
            let o = a.options()?;
            match &o.grid {
                Some(file) if pipeline::is_pipeline(file) => {
                    pipeline::run(&o, file, &mut reports).await
                }
                _ => sweep::run(&o, &mut reports).await,
            }
        }
        Command::Sync(a) => {
            let mut reports = Reports {
                db: a.db.clone(),
                dir: a.report_dir.clone(),
                enabled: !a.no_report,
            };
            sweep::sync(&a.db.db, a.sweep.as_deref(), a.following()?, &mut reports).await
        }
        Command::Status { db, sweep } => {
            let st = store::Store::open_reader(&db.db).await?;
            let chosen = query::choose(&st, sweep.sweep.as_deref()).await?;
            if chosen.notable {
                emit(&format!("{}\n", chosen.line))?;
            }
            emit(&query::status(&st, chosen.sweep.as_deref()).await?)
        }
        Command::Report(a) => {
            eprint!("{}", report::run(&a).await?);
            Ok(())
        }
        Command::Compare(a) => emit(&compare::run(&a).await?),
        Command::Results(a) => {
            let keys = parse_group_by(&a.group_by)?;
            let st = store::Store::open_reader(&a.db.db).await?;
            let chosen = query::choose(&st, a.sweep.sweep.as_deref()).await?;
            let text = query::results_text(
                &st,
                &a.db.db,
                chosen.sweep.as_deref(),
                a.split.as_deref(),
                a.test_set.as_deref(),
                &keys,
                a.format,
            )
            .await?;
            // A table says what it reads in its first line; CSV and JSON stay plain data
            // (the line goes to stderr).
            if a.format == query::Format::Table {
                emit(&format!("{}\n{text}", chosen.line))
            } else {
                eprintln!("{}", chosen.line);
                emit(&text)
            }
        }
        Command::Upgrade { db } => {
            let (before, after) = store::Store::upgrade(&db.db).await?;
            let what = if before == after {
                format!("schema version {after}, already this groundlab's")
            } else {
                format!("schema version {before} upgraded to {after}")
            };
            emit(&format!("{}: {what}\n", db.db.display()))
        }
        Command::Completions { shell } => {
            let mut script = Vec::new();
            clap_complete::generate(shell, &mut Cli::command(), "coordinator", &mut script);
            emit(&String::from_utf8_lossy(&script))
        }
        Command::Export {
            db,
            sweep,
            what,
            format,
            out,
        } => {
            let st = store::Store::open_reader(&db.db).await?;
            let chosen = query::choose(&st, sweep.sweep.as_deref()).await?;
            eprintln!("{}", chosen.line);
            let text = query::export(&st, chosen.sweep.as_deref(), what, format).await?;
            match out {
                Some(p) => Ok(groundlab_shared::atomic::write_atomic(&p, text.as_bytes())?),
                None => emit(&text),
            }
        }
    }
}

/// Writes `text` to stdout. A reader that went away (`| head`) is a normal end, not an
/// error: [`is_broken_pipe`] lets `main` exit quietly.
pub fn emit(text: &str) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    out.write_all(text.as_bytes())?;
    out.flush()?;
    Ok(())
}

/// Whether `e` is a write to a closed pipe.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// An error and its causes on one line, each cause once: library errors that print their
/// source (`{path}: {source}`) would otherwise show it again in the chain (sqlx's errors
/// came out three times).
pub fn message(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_cause_the_message_already_says_is_not_repeated() {
        let io = std::io::Error::other("disk image is malformed");
        let e = anyhow::Error::new(crate::store::StoreError::Io {
            path: "x.db".into(),
            source: io,
        })
        .context("export");
        assert_eq!(super::message(&e), "export: x.db: disk image is malformed");
        let e = anyhow::anyhow!("inner").context("outer");
        assert_eq!(super::message(&e), "outer: inner");
    }
}
