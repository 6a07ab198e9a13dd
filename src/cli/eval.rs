//! `echovla eval`: open-loop L2 / collision (EVAL.md), from files (`--pred P --gt G`) or by running a
//! dataset through servers (`--server URL[,URL…] --dataset D`: one server, a proxy, or several
//! replicas, each kept busy); prints the paper's Table I as markdown, or the report as JSON with
//! `--json`. Every predicted trajectory is also checked kinematically from its sample's `ego`
//! (`plan::feasibility`): the share of infeasible plans and their violations by kind, per emotion
//! (the prediction's `emotion`, or the server plan's).

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressStyle};

use super::checks::KinematicArgs;
use crate::plan::eval::{
    evaluate, markdown_table, read_jsonl, CollisionProtocol, Convention, EvalReport, GroundTruth,
    Prediction,
};
use crate::plan::feasibility::{self, feasibility};
use crate::plan::intent::{self, intent_report};
use crate::plan::kinematics::KinematicLimits;
use crate::plan::remote::{run_dataset, DatasetSample, RemoteConfig};

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Predictions (JSON Lines: token, trajectory, emotion?, meta_action?, arousal?,
    /// acoustic_arousal?).
    #[arg(long, requires = "gt", conflicts_with_all = ["server", "dataset"])]
    pub pred: Option<PathBuf>,
    /// Ground truth (JSON Lines: token, trajectory, mask?, objects?, ego?: the kinematic check's
    /// starting state, as /v1/plan's `ego`; emotion?, meta_action?, arousal?: what the command
    /// asked for and how it sounded, for the accuracy and per-emotion figures).
    #[arg(long, requires = "pred")]
    pub gt: Option<PathBuf>,
    /// Base URL of a running echovla server (or of a proxy in front of several); every dataset
    /// sample goes to URL/v1/plan. Several URLs (repeated, or comma-separated) share the samples,
    /// each with --concurrency requests in flight.
    #[arg(long, requires = "dataset", value_delimiter = ',', num_args = 1..)]
    pub server: Vec<String>,
    /// Dataset (JSON Lines: token, image, audio, prompt?, trajectory, objects?, ego?: sent as the
    /// request's `ego`; emotion?, meta_action?, arousal?: labels, as in --gt).
    #[arg(long, requires = "server")]
    pub dataset: Option<PathBuf>,
    /// Requests in flight at once, per --server URL.
    #[arg(long, default_value_t = 4)]
    pub concurrency: usize,
    /// Seconds before one request is given up.
    #[arg(long, default_value_t = 300)]
    pub timeout_s: u64,
    /// Write the per-sample server results here (JSON Lines).
    #[arg(long)]
    pub results: Option<PathBuf>,
    /// uniad: value at each horizon; stp3: mean up to each horizon.
    #[arg(long, default_value = "uniad")]
    pub convention: Convention,
    /// box: the ego box at each waypoint, heading along the path, against the ground-truth boxes (the
    /// paper's description); occupancy: UniAD's shifted, unrotated footprint on a 0.5 m grid.
    #[arg(long, default_value = "box")]
    pub collision: CollisionProtocol,
    /// Row label of the table.
    #[arg(long, default_value = "Ours")]
    pub name: String,
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub kinematics: KinematicArgs,
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let report = match (&args.pred, &args.gt, args.server.as_slice(), &args.dataset) {
        (Some(pred), Some(gt), [], None) => report_from_files(
            pred,
            gt,
            args.convention,
            args.collision,
            &args.kinematics.limits()?,
        )?,
        (None, None, [_, ..], Some(dataset)) => report_from_server(&args.server, dataset, &args)?,
        _ => bail!("give either --pred and --gt, or --server and --dataset"),
    };
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).context("serialising the report")?
        );
    } else {
        print!("{}", markdown_table(&[(&args.name, &report)]));
        if let Some(intent) = &report.intent {
            print!("\n{}", intent::markdown_table(intent));
        }
        if let Some(kinematics) = &report.kinematics {
            print!("\n{}", feasibility::markdown_table(kinematics));
        }
        for p in &report.problems {
            let line = p.line.map_or(String::new(), |l| format!(":{l}"));
            let token = p
                .token
                .as_deref()
                .map_or(String::new(), |t| format!(" [{t}]"));
            eprintln!("{}{line}{token}: {}", p.file, p.message);
        }
    }
    Ok(())
}

fn read(path: &Path) -> anyhow::Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))
}

/// Scores a predictions file against a ground-truth file.
pub fn report_from_files(
    pred: &Path,
    gt: &Path,
    convention: Convention,
    protocol: CollisionProtocol,
    limits: &KinematicLimits,
) -> anyhow::Result<EvalReport> {
    let (pred_name, gt_name) = (pred.display().to_string(), gt.display().to_string());
    let (truths, mut problems) = read_jsonl::<GroundTruth>(&read(gt)?, &gt_name);
    let (predictions, pred_problems) = read_jsonl::<Prediction>(&read(pred)?, &pred_name);
    problems.extend(pred_problems);
    let mut report = evaluate(
        &predictions,
        &truths,
        convention,
        protocol,
        (&pred_name, &gt_name),
        problems,
    );
    report.kinematics = Some(feasibility(&predictions, &truths, limits));
    report.intent = intent_report(&predictions, &truths, convention, protocol);
    Ok(report)
}

/// Runs every dataset sample through the servers at `urls`, writes `--results` if asked (each line
/// naming the URL that answered), prints how many samples each URL took, and scores the answers.
pub fn report_from_server(
    urls: &[String],
    dataset: &Path,
    args: &EvalArgs,
) -> anyhow::Result<EvalReport> {
    if urls.is_empty() {
        bail!("--server needs at least one URL");
    }
    let name = dataset.display().to_string();
    let limits = args.kinematics.limits()?;
    let (samples, mut problems) = read_jsonl::<DatasetSample>(&read(dataset)?, &name);
    let cfg = RemoteConfig {
        urls: urls.to_vec(),
        base_dir: dataset
            .parent()
            .map_or_else(|| PathBuf::from("."), Path::to_path_buf),
        concurrency: args.concurrency,
        timeout: Duration::from_secs(args.timeout_s),
    };
    let bar = ProgressBar::new(samples.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} samples, {msg} [{elapsed} < {eta}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let failures = std::sync::atomic::AtomicUsize::new(0);
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let results = runtime.block_on(run_dataset(&cfg, &samples, |r| {
        if r.error.is_some() {
            failures.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        bar.set_message(format!(
            "{} failed",
            failures.load(std::sync::atomic::Ordering::Relaxed)
        ));
        bar.inc(1);
    }));
    bar.finish();
    if urls.len() > 1 {
        for url in urls {
            let taken = results.iter().filter(|r| r.server.as_deref() == Some(url));
            let (answered, failed) = taken.fold((0, 0), |(a, f), r| {
                if r.error.is_none() {
                    (a + 1, f)
                } else {
                    (a, f + 1)
                }
            });
            eprintln!("{url}: {answered} samples answered, {failed} failed");
        }
    }
    if let Some(path) = &args.results {
        let lines: Vec<String> = results
            .iter()
            .map(serde_json::to_string)
            .collect::<Result<_, _>>()
            .context("serialising the per-sample results")?;
        std::fs::write(path, lines.join("\n") + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let truths: Vec<(usize, GroundTruth)> = samples
        .iter()
        .map(|(line, s)| (*line, s.ground_truth()))
        .collect();
    let mut predictions = Vec::new();
    for r in &results {
        match r.to_prediction(&name) {
            Ok(p) => predictions.push((r.line, p)),
            Err(problem) => problems.push(problem),
        }
    }
    // A failed sample is reported once, as the server problem, not again as "no prediction".
    let mut report = evaluate(
        &predictions,
        &truths,
        args.convention,
        args.collision,
        (&name, &name),
        problems,
    );
    let failed: Vec<&str> = results
        .iter()
        .filter(|r| r.error.is_some())
        .map(|r| r.token.as_str())
        .collect();
    report.problems.retain(|p| {
        !(p.message == "no prediction for this token"
            && p.token.as_deref().is_some_and(|t| failed.contains(&t)))
    });
    // Checked here, by this run's limits, whatever limits the server applied.
    report.kinematics = Some(feasibility(&predictions, &truths, &limits));
    report.intent = intent_report(&predictions, &truths, args.convention, args.collision);
    Ok(report)
}
