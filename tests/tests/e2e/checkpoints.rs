//! Runs that cannot be lost (issue 13), a checkpoint every step: the tiny distill job killed with
//! SIGKILL at 20 random moments ends bit-identical to an uninterrupted run, and a damaged checkpoint of
//! it is named and the previous one used; on the tiny sft job (the same step loop, no teacher cache),
//! SIGTERM saves and stops, and a run saved on 2 ranks resumes on 1 and one saved on 1 resumes on 2
//! with the next step's loss of the uninterrupted run; the distill job over two `ogd launch` "nodes"
//! and the sft job under Slurm's variables (no mpirun) train as one rank does, and a rank killed on
//! one node stops the other, named. Two tests, each in its own folder, so they run side by side.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::common::{json, latest_checkpoint, loss_gap, metrics, mpirun, mpirun_with, newest_checkpoint_step, ok, repo, run, tensors_difference};

/// Steps of the kill phase's run.
const KILL_STEPS: u64 = 40;

/// SplitMix64: the kill moments, from a seed the test prints (OGD_KILL_SEED overrides it).
struct Moments(u64);

impl Moments {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn losses(run: &Path) -> Vec<(u64, f64)> {
    metrics(&run.join("metrics.jsonl")).iter().filter_map(|l| Some((l["step"].as_u64()?, l.get("loss")?.as_f64()?))).collect()
}

/// The tiny world a test runs in, in its own folder: 24 frames, their reasoning set and the tiny
/// teacher-shaped model (the sft job's base); with `teacher_cache`, also the distill job's student
/// and its teacher (that model, sft'd for 2 steps) cached.
struct World {
    dir: ogd_tests::Scratch,
}

impl World {
    fn new(name: &str, teacher_cache: bool) -> World {
        let w = World { dir: ogd_tests::Scratch::new(&format!("checkpoints-{name}")) };
        let d = |p: &str| w.d(p);
        ok(&["-q", "data", "synth", "--out", &d("frames"), "--frames", "24", "--seed", "7", "--split", "val", "--frames-per-shard", "12"]);
        ok(&["-q", "data", "reflect", "--input", &d("frames/val_*"), "--out", &d("reasoning.jsonl")]);
        let tok = "tests/fixtures/tokenizer/tokenizer.json";
        ok(&["-q", "model", "init", "--config", "jobs/tiny/teacher-config.json", "--out", &d("model"), "--tokenizer", tok, "--seed", "1", "--std", "0.15"]);
        if teacher_cache {
            ok(&["-q", "model", "init", "--config", "jobs/tiny/student-config.json", "--out", &d("student"), "--tokenizer", tok, "--seed", "2", "--std", "0.15"]);
            let mut teacher: Vec<String> = ["-q", "sft", "--config", "jobs/sft-tiny.toml"].iter().map(|s| s.to_string()).collect();
            sets(&mut teacher, &w.common());
            sets(&mut teacher, &[format!("model.student={}", d("model")), "run.name=teacher".into(), "schedule.max_steps=2".into(), "distill.generate_eval=0".into()]);
            ok(&teacher);
            ok(&w.cache_teacher());
        }
        w
    }

    fn d(&self, p: &str) -> String {
        self.dir.join(p).display().to_string()
    }

    /// `ogd cache-teacher` of the distill job: the sft'd teacher over the reasoning set.
    fn cache_teacher(&self) -> Vec<String> {
        let d = |p: &str| self.d(p);
        let mut cache: Vec<String> = ["-q", "cache-teacher", "--config", "jobs/distill-tiny.toml"].iter().map(|s| s.to_string()).collect();
        sets(&mut cache, &self.common());
        sets(&mut cache, &[format!("model.teacher={}", d("model")), format!("model.teacher_adapter={}", d("runs/teacher/final/adapter")), format!("model.student={}", d("student"))]);
        cache
    }

    fn runs(&self) -> PathBuf {
        self.dir.join("runs")
    }

    fn common(&self) -> [String; 3] {
        [format!("run.out_dir={}", self.d("runs")), format!("data.reasoning={}", self.d("reasoning.jsonl")), format!("distill.cache={}", self.d("cache"))]
    }

    /// Run `name`'s command: the kill phase ("killed" and its reference) is `ogd distill` for
    /// KILL_STEPS steps, so its 20 kills land before it ends; "distill-*" `ogd distill` for 6; the
    /// rest `ogd sft` for 12. One thread,
    /// a checkpoint every step.
    fn job(&self, name: &str) -> Vec<String> {
        let kill_phase = name == "killed" || name == "straight-long";
        let (cmd, config, base, steps) = if kill_phase {
            ("distill", "jobs/distill-tiny.toml", self.d("student"), KILL_STEPS)
        } else if name.starts_with("distill-") {
            ("distill", "jobs/distill-tiny.toml", self.d("student"), 6)
        } else {
            ("sft", "jobs/sft-tiny.toml", self.d("model"), 12)
        };
        let mut v: Vec<String> = vec!["-q".into(), cmd.into(), "--config".into(), config.into()];
        sets(&mut v, &self.common());
        sets(
            &mut v,
            &[
                format!("run.name={name}"),
                format!("model.student={base}"),
                "run.threads=1".into(),
                format!("schedule.max_steps={steps}"),
                "distill.save_every=1".into(),
                "distill.eval_every=0".into(),
                "distill.generate_eval=0".into(),
            ],
        );
        v
    }

    fn adapter(&self, name: &str) -> PathBuf {
        self.runs().join(name).join("final/adapter/adapter_model.safetensors")
    }
}

fn sets(v: &mut Vec<String>, s: &[String]) {
    s.iter().for_each(|s| v.extend(["--set".to_string(), s.clone()]));
}

#[test]
fn killed_and_damaged_runs_end_as_the_uninterrupted_one() {
    let w = World::new("killed", true);
    let (runs, job) = (w.runs(), |name: &str| w.job(name));
    let adapter = |name: &str| w.adapter(name);

    // The uninterrupted run, timed: its start-up (until the first checkpoint) and its time per step
    // place the kill moments inside the training.
    let spawn = |name: &str| {
        let args = job(name);
        ogd_tests::ogd(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>()).current_dir(repo()).stderr(std::process::Stdio::piped()).spawn().unwrap()
    };
    let t0 = Instant::now();
    let mut child = spawn("straight-long");
    let mut startup = None;
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if startup.is_none() && runs.join("straight-long/checkpoints/latest").exists() {
            startup = Some(t0.elapsed());
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    assert!(status.success(), "{:?}", child.wait_with_output().unwrap());
    let (startup, length) = (startup.expect("a checkpoint every step"), t0.elapsed());
    // Where the step time changes (a test beside this one starts or ends), each resumed run's own
    // saves update it.
    let mut per_step = (length - startup) / (KILL_STEPS as u32 - 1);
    let reference_long = losses(&runs.join("straight-long"));
    assert_eq!(reference_long.iter().map(|l| l.0).collect::<Vec<_>>(), (1..=KILL_STEPS).collect::<Vec<_>>());

    // 20 kills, each time resuming: SIGKILL at a random moment within 1.2 steps after the resumed run's
    // first new checkpoint (so it trains a step or more each time: mid-step, or mid-save, a save every
    // step), and every fourth one exactly mid-save (OGD_FAULT stops the process once the save's folder
    // is made and its host copies taken, before the checkpoint thread writes them, as a kill would).
    let seed: u64 = std::env::var("OGD_KILL_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(13);
    eprintln!("kill moments from seed {seed} (OGD_KILL_SEED): start-up {:.2} s, {:.3} s a step", startup.as_secs_f64(), per_step.as_secs_f64());
    let mut moments = Moments(seed);
    let (mut killed, mut mid_save, mut finished) = (0, 0, false);
    let saved = || newest_checkpoint_step(&runs.join("killed"));
    // A save under way: a `.partial` folder made since `since` (older ones are left by earlier kills).
    let partial_since = |since: std::time::SystemTime| {
        std::fs::read_dir(runs.join("killed/checkpoints"))
            .map(|r| r.filter_map(|e| e.ok()).any(|e| e.file_name().to_string_lossy().ends_with(".partial") && e.metadata().and_then(|m| m.modified()).is_ok_and(|t| t >= since)))
            .unwrap_or(false)
    };
    while killed < 20 && !finished {
        if killed % 4 == 3 && saved() < KILL_STEPS - 1 {
            let since = std::time::SystemTime::now();
            let o = run(&job("killed"), &[("OGD_FAULT", &format!("save:{}", saved() + 1))]);
            assert_eq!(o.status.code(), Some(86), "{}", String::from_utf8_lossy(&o.stderr));
            assert!(partial_since(since), "stopped mid-save, the save is left partial");
            (killed, mid_save) = (killed + 1, mid_save + 1);
            continue;
        }
        let wait = 1.2 * moments.next();
        let (since, from) = (std::time::SystemTime::now(), saved());
        let mut child = spawn("killed");
        // When the run's first new checkpoint came, and its newest one and when.
        let mut trained: Option<Instant> = None;
        let mut last = (from, Instant::now());
        loop {
            if let Some(status) = child.try_wait().unwrap() {
                assert!(status.success(), "an unkilled run failed: {:?}", child.wait_with_output().unwrap());
                finished = true;
                break;
            }
            let now = saved();
            if now > last.0 {
                if trained.is_some() {
                    per_step = last.1.elapsed() / (now - last.0) as u32;
                }
                trained.get_or_insert_with(Instant::now);
                last = (now, Instant::now());
            }
            if trained.is_some_and(|t| t.elapsed() >= per_step.mul_f64(wait)) {
                child.kill().unwrap(); // SIGKILL
                child.wait().unwrap();
                killed += 1;
                mid_save += usize::from(partial_since(since));
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    eprintln!("killed {killed} times ({mid_save} with a save under way), at step {} when the kills ended, {:.3} s a step", saved(), per_step.as_secs_f64());
    // A timed kill lands 1 to 2.2 steps after the resumed run's previous checkpoint (its first new
    // checkpoint, then up to 1.2 steps of waiting); the mid-save ones add none. The 20 kills took 17
    // steps on this 2-core machine (seed 13), so 40 leave room for more than twice that.
    assert!(killed == 20, "only {killed} kills landed before the run finished");
    ok(&job("killed"));
    let gap = tensors_difference(&adapter("killed"), &adapter("straight-long"));
    assert!(gap == 0.0, "after {killed} kills the adapter differs from the uninterrupted run's by {gap:.2e}");
    assert_eq!(losses(&runs.join("killed")), reference_long, "each step logged once, with the uninterrupted run's loss");
    // TensorBoard's loader reads every scalar of metrics.jsonl back from <run>/tb, each step once.
    let tb = std::process::Command::new(ogd_tests::python()).args(["scripts/reference/compare_tensorboard.py", &runs.join("killed").display().to_string()]).current_dir(repo()).output().unwrap();
    assert!(tb.status.success(), "{}{}", String::from_utf8_lossy(&tb.stdout), String::from_utf8_lossy(&tb.stderr));
    // curves.png beside metrics.jsonl, redrawn at the end (its pixels are tested in plot.rs and metrics.rs).
    let curves = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(runs.join("killed/curves.png")).unwrap())).read_info().unwrap();
    assert_eq!((curves.info().width, curves.info().height), (800, 480));

    ok(&job("distill-straight"));
    // Two "nodes" on this machine (two `ogd launch --nnodes 2` over loopback, 2 ranks each) run the
    // tiny distill job (6 steps) to the 1-rank losses, the user's NCCL settings reaching every rank; then rank 3 (node 1)
    // killed at step 3 stops node 0 too, its rank 0 naming the rank, node and host that left.
    let nodes = |name: &str, env: &[(&str, &str)]| -> [std::process::Output; 2] {
        let port = std::net::TcpListener::bind(("127.0.0.1", 0)).unwrap().local_addr().unwrap().port().to_string();
        let spawn = |node: &str| {
            let mut v: Vec<String> = ["-q", "launch", "--nnodes", "2", "--node-rank", node, "--master-addr", "127.0.0.1", "--master-port", &port, "--nproc-per-node", "2", "--"].map(String::from).to_vec();
            v.extend(job(name).into_iter().skip(1));
            let mut c = ogd_tests::ogd(&v.iter().map(|s| s.as_str()).collect::<Vec<_>>());
            c.current_dir(repo()).env("NCCL_SOCKET_IFNAME", "lo").env("OGD_LOG", "warn,ogd_parallel=info").stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped());
            for (k, v) in env {
                c.env(k, v);
            }
            c.spawn().unwrap()
        };
        let (a, b) = (spawn("0"), spawn("1"));
        [a.wait_with_output().unwrap(), b.wait_with_output().unwrap()]
    };
    let [n0, n1] = nodes("distill-two-nodes", &[]);
    let (e0, e1) = (String::from_utf8_lossy(&n0.stderr), String::from_utf8_lossy(&n1.stderr));
    assert!(n0.status.success() && n1.status.success(), "node 0:\n{e0}\nnode 1:\n{e1}");
    let gap = loss_gap(&runs.join("distill-two-nodes"), &runs.join("distill-straight"));
    assert!(gap < 1e-5, "2 nodes x 2 ranks vs 1 rank: losses {gap:.2e} apart");
    assert_eq!(json(&runs.join("distill-two-nodes").join("summary.json"))["ranks"], 4);
    for (node, err) in [(0, &e0), (1, &e1)] {
        let joined: Vec<&str> = err.lines().filter(|l| l.contains("joining the ranks")).collect();
        assert!(joined.len() == 2 && joined.iter().all(|l| l.contains("NCCL_SOCKET_IFNAME=lo") && l.contains(&format!("node={node}"))), "node {node}: {err}");
    }
    let t = Instant::now();
    let [n0, n1] = nodes("distill-two-nodes-dead", &[("OGD_FAULT", "steps:3"), ("OGD_FAULT_RANK", "3")]);
    let (e0, e1) = (String::from_utf8_lossy(&n0.stderr), String::from_utf8_lossy(&n1.stderr));
    assert_eq!(n1.status.code(), Some(86), "node 1 exits with the dead rank's status: {e1}");
    assert!(e1.contains("ogd launch (node 1 of 2): rank 3 exited with status 86"), "{e1}");
    assert!(!n0.status.success() && e0.contains("rank 3 on node 1 (host ") && e0.contains("closed its connection"), "node 0 stops, naming the rank and node: {e0}");
    // Node 0's ranks failed only because rank 3 went first: their status says so, as does the launcher.
    assert_eq!(n0.status.code(), Some(76), "node 0 exits with the lost-peer status: {e0}");
    assert!(e0.contains("exited with status 76 (a peer's connection closed)"), "{e0}");
    assert!(t.elapsed() < Duration::from_secs(90), "the two nodes took {:?} to stop", t.elapsed());

    // A damaged checkpoint: one flipped bit in the newest is named, the previous one is used, and the
    // run still ends as the uninterrupted one.
    let latest = latest_checkpoint(&runs.join("killed"));
    assert!(latest.ends_with(format!("step-{KILL_STEPS:08}")), "{}", latest.display());
    let f = latest.join("optimizer.safetensors");
    let mut bytes = std::fs::read(&f).unwrap();
    let at = bytes.len() - 100;
    bytes[at] ^= 0x04;
    std::fs::write(&f, &bytes).unwrap();
    let _ = std::fs::remove_dir_all(runs.join("killed/final"));
    let o = ok(&job("killed").iter().map(|s| if s == "-q" { "-v".to_string() } else { s.clone() }).collect::<Vec<_>>());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(&format!("step-{KILL_STEPS:08}/optimizer.safetensors")) && err.contains("damaged"), "{err}");
    assert!(err.contains("resuming from") && err.contains(&format!("step-{:08}", KILL_STEPS - 1)), "{err}");
    assert!(tensors_difference(&adapter("killed"), &adapter("straight-long")) == 0.0);
    assert_eq!(losses(&runs.join("killed")), reference_long);
    let kept: Vec<String> = std::fs::read_dir(runs.join("killed/checkpoints")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert!(kept.len() == 3 && kept.contains(&"latest".to_string()), "run.keep_last_n = 2 keeps two: {kept:?}");
}

#[test]
fn stopped_resharded_and_launched_runs_end_as_uninterrupted_ones() {
    let w = World::new("sft", false);
    let (dir, runs, job) = (w.dir.to_path_buf(), w.runs(), |name: &str| w.job(name));
    let d = |p: &str| w.d(p);
    let adapter = |name: &str| w.adapter(name);
    ok(&job("straight"));
    let reference = losses(&runs.join("straight"));
    assert_eq!(reference.iter().map(|l| l.0).collect::<Vec<_>>(), (1..=12).collect::<Vec<_>>());

    // Saves by the clock: with no step interval, run.save_every_minutes (here 6 ms) alone saves as the
    // steps go, and run.keep_last_n keeps them all.
    let mut clock = job("clock");
    for set in ["distill.save_every=0", "run.save_every_minutes=0.0001", "run.keep_last_n=100"] {
        clock.extend(["--set".to_string(), set.to_string()]);
    }
    ok(&clock);
    let by_clock = std::fs::read_dir(runs.join("clock/checkpoints")).unwrap().filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with("step-")).count();
    assert!(by_clock >= 10, "{by_clock} checkpoints saved by the clock over 12 steps");

    // SIGTERM (preemption): saves at the end of the step, exits 75, and the same command resumes.
    // `args` started, sent SIGTERM once run `name` has its first checkpoint; its output.
    let terminated = |args: &[String], name: &str| -> std::process::Output {
        let mut child = ogd_tests::ogd(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>()).current_dir(repo()).stderr(std::process::Stdio::piped()).spawn().unwrap();
        let t = Instant::now();
        while !runs.join(name).join("checkpoints/latest").exists() {
            assert!(t.elapsed() < Duration::from_secs(120) && child.try_wait().unwrap().is_none(), "{name}: no checkpoint came");
            std::thread::sleep(Duration::from_millis(5));
        }
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        child.wait_with_output().unwrap()
    };
    let o = terminated(&job("term"), "term");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(75), "{err}");
    let stopped = json(&latest_checkpoint(&runs.join("term")).join("state.json"))["step"].as_u64().unwrap();
    assert!(err.contains(&format!("stopped by SIGTERM at step {stopped}")) && stopped < 12, "{err}");
    // `ogd export` of the stopped run (no final/ yet) takes its newest checkpoint's adapter.
    ok(&["-q", "export", "--checkpoint", &d("runs/term"), "--peft", &d("term-peft")]);
    let newest = latest_checkpoint(&runs.join("term"));
    assert!(tensors_difference(&dir.join("term-peft/adapter_model.safetensors"), &newest.join("adapter/adapter_model.safetensors")) == 0.0, "export of {}", newest.display());
    ok(&job("term"));
    assert!(tensors_difference(&adapter("term"), &adapter("straight")) == 0.0);

    // Elastic: killed after step 5 on 2 ranks (the checkpoint of step 5 may still be on its way to
    // disk, written in the background, so the newest whole one is of step 4 or 5), resumed on 1; and
    // the other way round. The next step's loss is the uninterrupted run's (within 1e-5: 2 ranks sum
    // gradients in another order).
    let fault = |np: usize, name: &str| -> usize {
        if np == 1 {
            let o = run(&job(name), &[("OGD_FAULT", "steps:5")]);
            assert_eq!(o.status.code(), Some(86), "{}", String::from_utf8_lossy(&o.stderr));
        } else {
            let o = mpirun_with(2, &job(name), &[("OGD_FAULT", "steps:5")], 600);
            assert!(!o.status.success(), "the fault point stops the 2-rank run");
        }
        let saved = newest_checkpoint_step(&runs.join(name)) as usize;
        assert!(saved == 4 || saved == 5, "{name}: newest checkpoint of step {saved}");
        saved
    };
    let two_to_one = fault(2, "two-to-one");
    ok(&job("two-to-one"));
    let one_to_two = fault(1, "one-to-two");
    let o = mpirun(2, &job("one-to-two"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for (name, saved) in [("two-to-one", two_to_one), ("one-to-two", one_to_two)] {
        let l = losses(&runs.join(name));
        let (next, want) = (l.iter().find(|s| s.0 == saved as u64 + 1).unwrap().1, reference[saved].1);
        let rel = (next - want).abs() / want.abs();
        assert!(rel < 1e-5, "{name}: step {} loss {next} vs {want} uninterrupted ({rel:.2e})", saved + 1);
        eprintln!("{name}: resumed from step {saved}, next-step loss within {rel:.1e} of the uninterrupted run's");
    }

    // `ogd launch` (no MPI: TCP rendezvous, as on the GPU machines): 2 ranks give the 1-rank run's
    // loss at every step, also with ZeRO-3; SIGTERM to the launcher reaches both ranks, which save and
    // stop; the same command resumes; a rank that dies takes the other down, named.
    let launch = |name: &str, extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = vec!["-q".into(), "launch".into(), "--nproc".into(), "2".into(), "--".into()];
        v.extend(job(name).into_iter().skip(1));
        for e in extra {
            v.push("--set".into());
            v.push(e.to_string());
        }
        v
    };
    for (name, extra) in [("launched", vec![]), ("launched-zero3", vec!["parallel.zero_optimization.stage=3"])] {
        ok(&launch(name, &extra));
        let gap = loss_gap(&runs.join(name), &runs.join("straight"));
        assert!(gap < 1e-5, "{name}: 2 ranks through ogd launch vs 1: losses {gap:.2e} apart");
        assert_eq!(json(&runs.join(name).join("summary.json"))["ranks"], 2);
        eprintln!("{name}: losses within {gap:.1e} of the 1-rank run's");
    }
    let o = terminated(&launch("launch-term", &[]), "launch-term");
    assert_eq!(o.status.code(), Some(75), "{}", String::from_utf8_lossy(&o.stderr));
    ok(&launch("launch-term", &[]));
    assert!(loss_gap(&runs.join("launch-term"), &runs.join("straight")) < 1e-5);
    let t = Instant::now();
    let o = run(&launch("launch-dead", &[]), &[("OGD_FAULT", "steps:3"), ("OGD_FAULT_RANK", "1")]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(86), "the failed rank's status: {err}");
    assert!(err.contains("rank 1 exited with status 86") && err.contains("rank 1 on node 0 (host ") && err.contains("closed its connection"), "{err}");
    assert!(t.elapsed() < Duration::from_secs(60), "the surviving rank took {:?} to stop", t.elapsed());
    // Slurm without mpirun (as `srun` starts jobs/launch/slurm-2node.sbatch's ranks, its variables set
    // here by hand, one rank on each of two "nodes"): the ranks meet at the node list's first host,
    // on the port the job id gives, and train as one rank does.
    let job_id = (std::process::id() % 3000).to_string(); // port 29500 + id: below the ephemeral range
    let ranks: Vec<_> = (0..2)
        .map(|r| {
            let rank = r.to_string();
            let mut c = ogd_tests::ogd(&job("slurm").iter().map(|s| s.as_str()).collect::<Vec<_>>());
            c.current_dir(repo()).stderr(std::process::Stdio::piped());
            for (k, v) in [("SLURM_PROCID", rank.as_str()), ("SLURM_NTASKS", "2"), ("SLURM_LOCALID", "0"), ("SLURM_NODEID", rank.as_str()), ("SLURM_TASKS_PER_NODE", "1(x2)"), ("SLURM_JOB_NODELIST", "localhost,localhost"), ("SLURM_JOB_ID", job_id.as_str())] {
                c.env(k, v);
            }
            c.spawn().unwrap()
        })
        .collect();
    for (r, c) in ranks.into_iter().enumerate() {
        let o = c.wait_with_output().unwrap();
        assert!(o.status.success(), "Slurm rank {r}: {}", String::from_utf8_lossy(&o.stderr));
    }
    assert!(loss_gap(&runs.join("slurm"), &runs.join("straight")) < 1e-5);
    assert_eq!(json(&runs.join("slurm").join("summary.json"))["ranks"], 2);
    // The same under mpirun: it ends the job, naming the rank.
    let t = Instant::now();
    let o = mpirun_with(2, &job("mpirun-dead"), &[("OGD_FAULT", "steps:3"), ("OGD_FAULT_RANK", "1")], 120);
    let all = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(!o.status.success() && o.status.code() != Some(124), "mpirun: {:?}\n{all}", o.status);
    // Open MPI names a process [[job,1],rank] with its exit code.
    assert!(all.contains("],1]") && all.contains("86"), "mpirun names the dead rank:\n{all}");
    assert!(t.elapsed() < Duration::from_secs(60), "mpirun took {:?} to end the job", t.elapsed());

    // The frozen base changed under a run (same path, other weights): its checkpoints are refused,
    // naming the file, instead of continuing the adapter over another model.
    ok(&["-q", "model", "init", "--config", "jobs/tiny/teacher-config.json", "--out", &d("other"), "--tokenizer", "tests/fixtures/tokenizer/tokenizer.json", "--seed", "2", "--std", "0.15"]);
    std::fs::copy(dir.join("other/model.safetensors"), dir.join("model/model.safetensors")).unwrap();
    let mut longer = job("term");
    longer.extend(["--set".into(), "schedule.max_steps=14".into()]);
    let o = run(&longer, &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("trained on another base model") && err.contains("model.safetensors"), "{err}");
}

/// A finished run started again (resume auto) says so and writes nothing; one killed in its end phase
/// (final/ written, summary.json not yet) ends with every metrics line once (issue 34, 1: the rerun
/// appended the last held-out line a second time).
#[test]
fn a_finished_run_started_again_writes_nothing() {
    let w = World::new("finished", false);
    let job = w.job("done");
    ok(&job);
    let run = w.runs().join("done");
    let read = |f: &str| std::fs::read(run.join(f)).unwrap();
    let (metrics_then, summary_then) = (read("metrics.jsonl"), read("summary.json"));
    let last = metrics(&run.join("metrics.jsonl"));
    assert!(last.iter().any(|l| l["step"] == 12 && l.get("eval_loss").is_some()), "the run ends with a held-out line: {last:?}");
    // Again, with its log on stderr (not -q).
    let loud: Vec<String> = job.iter().filter(|a| *a != "-q").cloned().collect();
    let out = ok(&loud);
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(said.contains("run complete at step 12: nothing to do"), "{said}");
    assert_eq!(read("metrics.jsonl"), metrics_then, "metrics.jsonl untouched");
    assert_eq!(read("summary.json"), summary_then, "summary.json untouched");
    // Killed after the end phase's held-out line but before summary.json: the rerun finishes the end
    // phase and writes each (step, kind) once.
    std::fs::remove_file(run.join("summary.json")).unwrap();
    ok(&job);
    assert_eq!(read("metrics.jsonl"), metrics_then, "no line twice after an end-phase resume");
    assert!(run.join("summary.json").exists());
}

/// `cache-teacher` again over a cache with a truncated shard names the shard and recomputes it (issue
/// 34, 2: it said "complete" and left it, and distill failed on it); once sound and complete, it has
/// nothing to do and writes nothing.
#[test]
fn cache_teacher_recomputes_a_damaged_shard() {
    let w = World::new("cache-repair", true);
    let cache = w.dir.join("cache");
    let manifest = || json(&cache.join("manifest.json"));
    let shards = manifest()["shards"].as_array().unwrap().len();
    assert!(shards >= 2, "{shards} shards");
    let shard = cache.join("shard-00001.safetensors");
    let len = std::fs::metadata(&shard).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&shard).unwrap().set_len(len - 100).unwrap();
    let loud = |v: Vec<String>| -> Vec<String> { v.into_iter().filter(|a| a != "-q").collect() };
    let out = ok(&loud(w.cache_teacher()));
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(said.contains("shard-00001.safetensors") && said.contains("truncated") && said.contains("recomputing 1 damaged shard"), "{said}");
    let m = manifest();
    assert_eq!(m["complete"], true);
    let samples: usize = m["shards"].as_array().unwrap().iter().map(|s| s["samples"].as_array().unwrap().len()).sum();
    assert_eq!(samples, 24, "every frame cached once: {m}");
    let t = std::fs::metadata(cache.join("manifest.json")).unwrap().modified().unwrap();
    let out = ok(&loud(w.cache_teacher()));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nothing to do"), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(std::fs::metadata(cache.join("manifest.json")).unwrap().modified().unwrap(), t, "nothing written");
    // The repaired cache trains.
    let mut distill = w.job("killed");
    sets(&mut distill, &["run.name=after-repair".into(), "schedule.max_steps=2".into()]);
    ok(&distill);
    assert!(w.runs().join("after-repair/summary.json").exists());
}
