//! `statedrive replay`: a recorded CARLA100 episode through the [`Runtime`]
//! (the same RX checks, control core, guard, TX schedule and TX path as the
//! vehicle), with the file CAN backend. The loop, the CAN log, the
//! telemetry and the summary are the library's ([`statedrive::replay`]);
//! this command loads the bundle for the episode's frame size (the compact
//! form's frames are already preprocessed), and writes `OUT` all or
//! nothing ([`OutputDir`]): a replay that fails leaves an earlier `OUT` as
//! it was.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result};

use statedrive::Runtime;
use statedrive::files::OutputDir;
use statedrive::io::camera::RgbImage;
use statedrive::io::carla100::Episode;
use statedrive::model::tract_policy::TractPolicy;
use statedrive::replay::{Explain, replay};

use crate::interface::VehicleArgs;

/// `statedrive replay` arguments.
#[derive(clap::Args)]
pub struct ReplayArgs {
    /// The bundle folder.
    #[arg(long)]
    pub bundle: PathBuf,
    /// The episode folder (CARLA100 format).
    #[arg(long)]
    pub episode: PathBuf,
    /// Output folder: can.log, telemetry.jsonl, summary.txt.
    #[arg(long)]
    pub out: PathBuf,
    /// Also draw the attention maps (both stages, the outputs written on
    /// them) into this folder: explain_FRAME.png.
    #[arg(long)]
    pub explain: Option<PathBuf>,
    /// With --explain: every this many ticks that ran the policy.
    #[arg(long, default_value_t = 1, requires = "explain", value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub every: u64,
    /// The vehicle: config, DBC and mapping.
    #[command(flatten)]
    pub vehicle: VehicleArgs,
}

/// The files replay writes into `--out`: the only ones an earlier `--out`
/// may hold for replay to replace it.
const OUTPUTS: [&str; 3] = ["can.log", "telemetry.jsonl", "summary.txt"];

pub fn run(args: ReplayArgs) -> Result<()> {
    // --explain apart from OUT (each replaces its folder whole: one inside the other, or
    // the same, would lose the other's files).
    if let Some(d) = &args.explain {
        let abs = |p: &std::path::Path| {
            std::path::absolute(p).with_context(|| format!("{}: no absolute path", p.display()))
        };
        let (o, e) = (abs(&args.out)?, abs(d)?);
        if o.starts_with(&e) || e.starts_with(&o) {
            anyhow::bail!(
                "--explain {}: must be a folder apart from --out {} (neither inside the other)",
                d.display(),
                args.out.display()
            );
        }
    }
    let (cfg, db, map) = args.vehicle.load()?;
    let episode = Episode::open(&args.episode)?;
    let first = RgbImage::load(&episode.frames[0].image)?;
    let (w, h) = (first.width, first.height);
    let (bundle, policy) = if episode.compact {
        // The compact form: frames already cropped and resized by the
        // bundle's preprocessing; cropping them again would feed the model
        // a strip of a strip.
        let model = (
            statedrive::model::contract::IMAGE_WIDTH,
            statedrive::model::contract::IMAGE_HEIGHT,
        );
        if (w, h) != model {
            anyhow::bail!(
                "{}: {w}x{h}, but metadata.json says compact (frames of {}x{})",
                episode.frames[0].image.display(),
                model.0,
                model.1
            );
        }
        TractPolicy::load_applied(&args.bundle)?
    } else {
        TractPolicy::load(&args.bundle, w, h)?
    };
    // All or nothing: written in a temporary sibling, put in place at the end.
    let out = OutputDir::create(&args.out, &OUTPUTS)?;
    let dir = out.path().to_path_buf();
    let view = statedrive::explain::View {
        crop: policy.crop_box(),
        grid: policy.token_grid(),
    };
    let two_stage = bundle.manifest().model.has_stop_stage();
    let rt = Runtime::new(policy, cfg, db, map, (w, h));
    let telemetry_path = dir.join("telemetry.jsonl");
    let mut telemetry = std::io::BufWriter::new(
        std::fs::File::create(&telemetry_path)
            .with_context(|| format!("{}: cannot create", telemetry_path.display()))?,
    );
    let mut can_log = String::new();
    // The explanations: their own folder, all or nothing too.
    let explain_dir = args
        .explain
        .as_deref()
        .map(|d| OutputDir::create_owning(d, &is_explanation))
        .transpose()?;
    let mut write_png = |frame: usize, pic: &[u8]| -> std::io::Result<()> {
        let Some(d) = &explain_dir else { return Ok(()) };
        let p = d.path().join(format!("explain_{frame:05}.png"));
        image::save_buffer(&p, pic, 2 * w as u32, h as u32, image::ColorType::Rgb8)
            .map_err(|e| std::io::Error::other(format!("{}: {e}", p.display())))
    };
    let explain = explain_dir.as_ref().map(|_| Explain {
        every: args.every as usize,
        view,
        two_stage,
        sink: &mut write_png,
    });
    let summary = replay(
        rt,
        &episode,
        (w, h),
        &args.bundle.display().to_string(),
        &mut can_log,
        &mut telemetry,
        explain,
    )?;
    telemetry.flush().context("telemetry.jsonl: write failed")?;
    let log_path = dir.join("can.log");
    std::fs::write(&log_path, &can_log)
        .with_context(|| format!("{}: cannot write", log_path.display()))?;
    let s = format!(
        "{summary}  outputs: {} and {}\n",
        args.out.join("can.log").display(),
        args.out.join("telemetry.jsonl").display()
    );
    std::fs::write(dir.join("summary.txt"), &s)
        .with_context(|| format!("{}: cannot write", dir.join("summary.txt").display()))?;
    out.commit()?;
    if let Some(d) = explain_dir {
        d.commit()?;
    }
    print!("{s}");
    Ok(())
}

/// A file `--explain` writes: `explain_NNNNN.png`.
fn is_explanation(name: &str) -> bool {
    name.strip_prefix("explain_")
        .and_then(|n| n.strip_suffix(".png"))
        .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
}
