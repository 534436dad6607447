//! `ogd data synth` and `ogd data inspect`: make synthetic WOD-E2E shards, and look inside any shard.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressStyle};
use ogd_data::frame::E2eFrame;
use ogd_data::synth::{synth_frame, SynthOptions};
use ogd_data::tfrecord::{expand_globs, for_each_record, TfRecordWriter};
use ogd_data::DataError;
use serde::Serialize;

#[derive(clap::Subcommand, Debug)]
pub enum DataCommand {
    /// Write frames of the synthetic driving world as WOD-E2E TFRecord shards.
    Synth(SynthArgs),
    /// Print the frames of TFRecord shards (files or globs), one line each.
    Inspect(InspectArgs),
    /// Write the reasoning set: a teacher's reflective reasoning for each frame, appended to a JSONL
    /// file; frames already there are skipped (resumable).
    Reflect(ReflectArgs),
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Teacher {
    /// Reasoning from the synthetic world's scene facts and the verbalized expert trajectory, in three
    /// rounds (observe, reflect on the expert's outcome, decide).
    Template,
    /// The "standard reasoning" ablation: one round from the scene alone, no expert trajectory.
    TemplateSingle,
}

#[derive(clap::Args, Debug)]
pub struct ReflectArgs {
    /// TFRecord files or globs.
    #[arg(long = "input", required = true)]
    pub inputs: Vec<String>,
    /// The reasoning set (JSONL), created or extended.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value = "template")]
    pub teacher: Teacher,
    /// Skip and count corrupt records instead of stopping at the first.
    #[arg(long)]
    pub skip_corrupt: bool,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    Train,
    Val,
}

#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 64)]
    pub frames: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// `val` frames carry three rated trajectories each.
    #[arg(long, value_enum, default_value = "train")]
    pub split: Split,
    /// Camera image size (the real cameras are about 972 x 1079; small keeps tests fast).
    #[arg(long, default_value_t = 448)]
    pub width: u32,
    #[arg(long, default_value_t = 448)]
    pub height: u32,
    #[arg(long, default_value_t = 256)]
    pub frames_per_shard: u64,
    #[arg(long, default_value_t = 90)]
    pub jpeg_quality: u8,
    /// `plain`, or `signals`: half the frames meet a traffic light whose state (a few pixels of the
    /// front camera) decides whether the expert stops (docs/data.md).
    #[arg(long, value_enum, default_value = "plain")]
    pub world: WorldArg,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum WorldArg {
    Plain,
    Signals,
}

#[derive(clap::Args, Debug)]
pub struct InspectArgs {
    /// TFRecord files or globs.
    #[arg(required = true)]
    pub files: Vec<String>,
    /// One JSON object per frame instead of a summary line.
    #[arg(long)]
    pub json: bool,
    /// Skip and count corrupt records instead of stopping at the first.
    #[arg(long)]
    pub skip_corrupt: bool,
    /// Also write each camera's JPEG to DIR/<frame>_<CAMERA>.jpg.
    #[arg(long, value_name = "DIR")]
    pub images: Option<PathBuf>,
}

pub fn run(cmd: &DataCommand) -> anyhow::Result<()> {
    match cmd {
        DataCommand::Synth(a) => synth(a),
        DataCommand::Inspect(a) => inspect(a),
        DataCommand::Reflect(a) => reflect(a),
    }
}

fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {per_sec} eta {eta}").expect("template").progress_chars("=> "));
    bar.set_message(what.to_string());
    bar
}

fn synth(a: &SynthArgs) -> anyhow::Result<()> {
    if a.frames_per_shard == 0 || a.width == 0 || a.height == 0 || a.width > 4096 || a.height > 4096 {
        bail!("--frames-per-shard, --width and --height must be positive (images at most 4096 px)");
    }
    let _span = tracing::info_span!("synth", out = %a.out.display(), frames = a.frames, seed = a.seed).entered();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let world = match a.world {
        WorldArg::Plain => ogd_data::synth::World::Plain,
        WorldArg::Signals => ogd_data::synth::World::Signals,
    };
    let opts = SynthOptions { seed: a.seed, width: a.width, height: a.height, jpeg_quality: a.jpeg_quality, rated: a.split == Split::Val, world };
    let split = match a.split {
        Split::Train => "training",
        Split::Val => "val",
    };
    let shards = a.frames.div_ceil(a.frames_per_shard);
    let bar = progress(a.frames, "synth");
    let mut skipped = 0;
    for k in 0..shards {
        let path = a.out.join(format!("{split}_seed{}.tfrecord-{k:05}-of-{shards:05}", a.seed));
        let range = k * a.frames_per_shard..((k + 1) * a.frames_per_shard).min(a.frames);
        // A shard appears only complete (written to .partial, then renamed): one that exists is done.
        if path.exists() {
            skipped += 1;
            bar.inc(range.end - range.start);
            continue;
        }
        let partial = path.with_extension("partial");
        let mut w = TfRecordWriter::create(&partial)?;
        // A frame is a pure function of (options, index): render a thread's worth at once, write in order
        // (the same bytes as one thread; five real-sized cameras take ~0.5 s a frame to draw and encode).
        let threads = std::thread::available_parallelism().map_or(1, |t| t.get()) as u64;
        let mut next = range.start;
        while next < range.end {
            let batch = next..(next + threads).min(range.end);
            let records: Vec<Vec<u8>> = std::thread::scope(|scope| {
                let handles: Vec<_> = batch.clone().map(|i| scope.spawn(move || synth_frame(&opts, i).0.encode())).collect();
                handles.into_iter().map(|h| h.join().expect("a synth thread panicked")).collect()
            });
            for r in &records {
                w.write(r).with_context(|| format!("writing {}", partial.display()))?;
                bar.inc(1);
            }
            next = batch.end;
        }
        let f = w.finish().with_context(|| format!("writing {}", partial.display()))?;
        f.get_ref().sync_all().with_context(|| format!("syncing {}", partial.display()))?;
        std::fs::rename(&partial, &path).with_context(|| format!("renaming {} to {}", partial.display(), path.display()))?;
    }
    bar.finish_and_clear();
    tracing::info!(shards, skipped_existing = skipped, "wrote {} frames to {}", a.frames, a.out.display());
    Ok(())
}

#[derive(Serialize)]
struct Past {
    x: Vec<f32>,
    y: Vec<f32>,
    vx: Vec<f32>,
    vy: Vec<f32>,
    ax: Vec<f32>,
    ay: Vec<f32>,
}

#[derive(Serialize)]
struct Xy {
    x: Vec<f32>,
    y: Vec<f32>,
}

#[derive(Serialize)]
struct Rater {
    x: Vec<f32>,
    y: Vec<f32>,
    score: Option<f32>,
}

#[derive(Serialize)]
struct Cam {
    name: String,
    width: u32,
    height: u32,
}

#[derive(Serialize)]
struct FrameJson {
    name: String,
    intent: &'static str,
    past: Past,
    future: Xy,
    raters: Vec<Rater>,
    cameras: Vec<Cam>,
}

fn frame_json(f: E2eFrame, file: &Path, offset: u64) -> anyhow::Result<FrameJson> {
    let mut cameras = Vec::with_capacity(f.images.len());
    for img in &f.images {
        let what = format!("{}: record at offset {offset}: camera {}", file.display(), img.name.name());
        let (width, height) = ogd_data::image::jpeg_dimensions(&img.image, &what)?;
        cameras.push(Cam { name: img.name.name(), width, height });
    }
    Ok(FrameJson {
        intent: f.intent().name(),
        past: Past { x: f.past.pos_x, y: f.past.pos_y, vx: f.past.vel_x, vy: f.past.vel_y, ax: f.past.accel_x, ay: f.past.accel_y },
        future: Xy { x: f.future.pos_x, y: f.future.pos_y },
        raters: f.preference.into_iter().map(|p| Rater { x: p.pos_x, y: p.pos_y, score: p.preference_score }).collect(),
        cameras,
        name: f.name,
    })
}

fn inspect(a: &InspectArgs) -> anyhow::Result<()> {
    let files = expand_globs(&a.files)?;
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut undecodable = 0u64;
    let stats = for_each_record(&files, a.skip_corrupt, |file, rec| {
        let frame = match E2eFrame::decode(&rec.data) {
            Ok(f) => f,
            Err(source) => {
                let e = DataError::Decode { file: file.to_path_buf(), offset: rec.offset, source };
                if a.skip_corrupt {
                    tracing::warn!("skipping: {e}");
                    undecodable += 1;
                    return Ok(());
                }
                return Err(e);
            }
        };
        if let Some(dir) = &a.images {
            std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
            for img in &frame.images {
                let p = dir.join(format!("{}_{}.jpg", frame.name.replace('/', "_"), img.name.name()));
                std::fs::write(&p, &img.image).map_err(|e| DataError::io(&p, e))?;
            }
        }
        let j = frame_json(frame, file, rec.offset).map_err(|e| DataError::BadInput { what: "image".into(), message: format!("{e:#}") })?;
        let line = if a.json {
            serde_json::to_string(&j).expect("serializable")
        } else {
            let cams: Vec<String> = j.cameras.iter().map(|c| format!("{}:{}x{}", c.name, c.width, c.height)).collect();
            format!(
                "{}  {}  past {}  future {}  raters {}  cameras {}",
                j.name,
                j.intent,
                j.past.x.len(),
                j.future.x.len(),
                j.raters.len(),
                cams.join(",")
            )
        };
        match writeln!(out, "{line}") {
            // The reader went away (`| head`): stop quietly.
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => std::process::exit(0),
            r => r.map_err(|e| DataError::io(Path::new("<stdout>"), e)),
        }
    })?;
    out.flush()?;
    let corrupt = stats.corrupt + undecodable;
    if corrupt > 0 {
        eprintln!("{} records read, {corrupt} corrupt records skipped", stats.records);
    }
    Ok(())
}

fn reflect(a: &ReflectArgs) -> anyhow::Result<()> {
    let _span = tracing::info_span!("reflect", out = %a.out.display()).entered();
    let files = expand_globs(&a.inputs)?;
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut set = ogd_data::reasoning::SetWriter::open(&a.out)?;
    let already = set.len();
    let bar = ProgressBar::new_spinner();
    bar.set_style(ProgressStyle::with_template("reflect {pos} frames {per_sec} {msg}").expect("template"));
    let (mut written, mut skipped, mut no_future) = (0u64, 0u64, 0u64);
    let stats = for_each_record(&files, a.skip_corrupt, |file, rec| {
        let frame = E2eFrame::decode(&rec.data).map_err(|source| DataError::Decode { file: file.to_path_buf(), offset: rec.offset, source })?;
        bar.inc(1);
        if set.contains(&frame.name) {
            skipped += 1;
            return Ok(());
        }
        let style = match a.teacher {
            Teacher::Template => ogd_data::reasoning::TemplateStyle::Reflective,
            Teacher::TemplateSingle => ogd_data::reasoning::TemplateStyle::SingleRound,
        };
        match ogd_data::reasoning::template_record(&frame, file, rec.offset, style)? {
            Some(r) => {
                set.append(&r)?;
                written += 1;
            }
            None => no_future += 1,
        }
        Ok(())
    })?;
    set.sync()?;
    bar.finish_and_clear();
    tracing::info!(written, skipped_present = skipped, without_future = no_future, corrupt = stats.corrupt, "reasoning set {} now has {} frames (had {already})", a.out.display(), set.len());
    Ok(())
}
