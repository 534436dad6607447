//! `ogd serve` and `ogd reflect` on loopback with a tiny student: the standard OpenAI client gets the
//! tokens `ogd generate` gives (plain and streamed) and 4xx JSON errors for bad requests; `ogd reflect`
//! sends three requests per frame with the expected messages, resumes after a kill without repeating a
//! frame, and survives a server answering 429s, 500s, slow and malformed replies.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::{ok, repo, run};
use serde_json::Value;

/// A running `ogd serve`, killed when dropped.
struct Server {
    child: Child,
    base: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(model: &Path, extra: &[&str]) -> Server {
    let mut c = Command::new(ogd_tests::ogd_bin());
    c.current_dir(repo()).args(["-q", "serve", "--model", &model.display().to_string(), "--port", "0"]).args(extra).stdout(Stdio::piped()).stderr(Stdio::inherit());
    let mut child = c.spawn().unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let base = line.trim().rsplit(' ').next().unwrap_or_default().to_string();
    assert!(base.starts_with("http://127.0.0.1:") && base.ends_with("/v1"), "no address in {line:?}");
    Server { child, base }
}

fn lines(p: &Path) -> Vec<Value> {
    std::fs::read_to_string(p).unwrap_or_default().lines().filter(|l| !l.is_empty()).map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn setup(name: &str, frames: u32) -> (ogd_tests::Scratch, impl Fn(&str) -> String) {
    let dir = ogd_tests::Scratch::new(&format!("serve-{name}"));
    let d = {
        let dir = dir.to_path_buf();
        move |p: &str| dir.join(p).display().to_string()
    };
    ok(&["-q", "model", "init", "--config", "jobs/tiny/student-config.json", "--out", &d("student"), "--tokenizer", "tests/fixtures/tokenizer/tokenizer.json", "--seed", "2", "--std", "0.15"]);
    ok(&["-q", "data", "synth", "--out", &d("frames"), "--frames", &frames.to_string(), "--seed", "5", "--width", "448", "--height", "448"]);
    (dir, d)
}

#[test]
fn the_openai_client_gets_what_generate_gives() {
    let (dir, d) = setup("client", 1);
    ok(&["-q", "data", "inspect", &d("frames/training_*"), "--images", &d("jpeg")]);
    let image = std::fs::read_dir(dir.join("jpeg")).unwrap().map(|e| e.unwrap().path()).find(|p| p.to_string_lossy().ends_with("_FRONT.jpg")).unwrap();
    let image = image.display().to_string();
    let prompt = "Describe the road ahead.";
    let want: Value = serde_json::from_slice(&ok(&["-q", "generate", "--model", &d("student"), "--prompt", prompt, "--image", &image, "--max-tokens", "12", "--json"]).stdout).unwrap();
    let want_text = want["text"].as_str().unwrap();
    assert_eq!(want["ids"].as_array().unwrap().len(), 12, "the random student runs to max_tokens: {want}");

    let server = serve(&dir.join("student"), &["--api-key", "secret", "--max-body-bytes", "200000"]);
    let out = Command::new(ogd_tests::python())
        .args(["scripts/reference/openai_client_check.py", "--base-url", &server.base, "--image", &image, "--prompt", prompt, "--max-tokens", "12", "--api-key", "secret", "--max-body-bytes", "200000"])
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(out.status.success(), "openai_client_check.py failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(got["models"], serde_json::json!(["student"]));
    assert_eq!(got["text"], want_text, "plain answer: {got}");
    assert_eq!(got["stream_text"], want_text, "streamed answer: {got}");
    assert!(got["stream_pieces"].as_u64().unwrap() > 1, "streamed in pieces: {got}");
    assert_eq!((got["finish"].as_str(), got["stream_finish"].as_str()), (Some("length"), Some("length")));
    assert_eq!(got["usage"]["completion_tokens"], 12);
    assert_eq!(got["usage"]["prompt_tokens"], want["prompt_tokens"]);
    assert_eq!(got["stream_usage"], got["usage"]);
    for (name, status, says) in [
        ("empty_messages", 400, "messages"),
        ("unknown_model", 404, "no-such-model"),
        ("bad_temperature", 400, "temperature"),
        ("bad_image", 400, "image_url"),
        ("not_json", 400, "not a chat completions request"),
        ("too_large", 413, "exceeds 200000 bytes"),
        ("wrong_key", 401, "API key"),
    ] {
        let e = &got["errors"][name];
        assert_eq!(e["status"], status, "{name}: {e}");
        let message = e["body"]["error"]["message"].as_str().unwrap_or_default();
        assert!(message.contains(says), "{name}: {message:?} should say {says:?}");
    }
    assert_eq!(got["after"], want_text, "the server answers after the bad requests");
    // /health answers without the key.
    let addr = server.base.trim_start_matches("http://").trim_end_matches("/v1").to_string();
    let mut s = std::net::TcpStream::connect(&addr).unwrap();
    std::io::Write::write_all(&mut s, b"GET /health HTTP/1.0\r\n\r\n").unwrap();
    let mut reply = String::new();
    std::io::Read::read_to_string(&mut s, &mut reply).unwrap();
    assert!(reply.starts_with("HTTP/1.0 200") && reply.contains(r#"{"status":"ok"}"#), "{reply}");
    drop(server);
}

fn reflect_args<'a>(d: &'a dyn Fn(&str) -> String, base: &'a str, extra: &[&'a str]) -> Vec<String> {
    let mut v: Vec<String> = ["-q", "reflect", "--input", &d("frames/training_*"), "--out", &d("set.jsonl"), "--endpoint", base, "--max-tokens", "6"].iter().map(|s| s.to_string()).collect();
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

#[test]
fn reflect_asks_three_rounds_per_frame_and_resumes() {
    let (dir, d) = setup("reflect", 6);
    let log = d("requests.jsonl");
    let server = serve(&dir.join("student"), &["--request-log", &log, "--max-batch", "4"]);
    // Killed midway (the first frames done), then run again: every frame once.
    let mut first = Command::new(ogd_tests::ogd_bin());
    first.current_dir(repo()).args(reflect_args(&d, &server.base, &["--concurrency", "1"])).stdout(Stdio::null()).stderr(Stdio::null());
    let mut child = first.spawn().unwrap();
    let set = dir.join("set.jsonl");
    let t0 = Instant::now();
    while lines(&set).len() < 2 && t0.elapsed() < Duration::from_secs(300) {
        std::thread::sleep(Duration::from_millis(50));
    }
    // SIGKILL: no chance to tidy up.
    child.kill().unwrap();
    child.wait().unwrap();
    std::thread::sleep(Duration::from_millis(300)); // requests already on the wire reach the log
    let before = std::fs::read_to_string(&set).unwrap();
    let done_before = lines(&set).len();
    assert!((2..6).contains(&done_before), "killed midway: {done_before} frames done");
    let sent_before = lines(Path::new(&log)).len();
    assert!(sent_before >= 3 * done_before, "{sent_before} requests for {done_before} frames");
    let o = ok(&reflect_args(&d, &server.base, &["--concurrency", "3"]));
    let summary = String::from_utf8_lossy(&o.stderr);
    let left = 6 - done_before;
    assert!(summary.contains(&format!("{left} frames written, 0 failed")) && summary.contains(&format!("{done_before} already present")), "{summary}");
    let after = std::fs::read_to_string(&set).unwrap();
    assert!(after.starts_with(&before), "the first run's lines are kept as they were");
    let recs = lines(&set);
    let mut names: Vec<&str> = recs.iter().map(|r| r["frame"].as_str().unwrap()).collect();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), 6, "six frames, none twice");
    for r in &recs {
        assert_eq!(r["teacher"], "openai:student");
        assert_eq!(r["prompt_version"], "reflect-v1/rounds-3");
        assert!(!r["reasoning"].as_str().unwrap().is_empty());
        assert!(!r["waypoints_text"].as_str().unwrap().is_empty());
    }
    // The resumed run: three requests for each frame it did, and only for those.
    let all = lines(Path::new(&log));
    let reqs = &all[sent_before..];
    assert_eq!(reqs.len(), 3 * left, "{} requests for {left} frames", reqs.len());
    let text_of = |r: &Value| -> String {
        let c = &r["messages"][1]["content"];
        match c.as_array() {
            Some(parts) => parts.iter().filter_map(|p| p["text"].as_str()).collect::<Vec<_>>().join(""),
            None => c.as_str().unwrap_or_default().to_string(),
        }
    };
    let images_of = |r: &Value| r["messages"][1]["content"].as_array().map_or(0, |p| p.iter().filter(|p| p["type"] == "image_url").count());
    let bottom_up: Vec<&Value> = reqs.iter().filter(|r| text_of(r).contains("From the camera images, describe the scene")).collect();
    let top_down: Vec<&Value> = reqs.iter().filter(|r| text_of(r).contains("An expert driver then did this")).collect();
    let summary_reqs: Vec<&Value> = reqs.iter().filter(|r| text_of(r).contains("Scene-only analysis")).collect();
    assert_eq!([bottom_up.len(), top_down.len(), summary_reqs.len()], [left; 3], "one request of each round per frame");
    for r in bottom_up.iter().chain(&top_down) {
        assert_eq!(r["messages"][0]["role"], "system");
        assert_eq!(images_of(r), 5, "the five cameras as images");
        assert!(text_of(r).contains("FRONT: ") && text_of(r).contains("route command is: GO_"), "{}", text_of(r));
        assert_eq!(r["max_tokens"], 6);
        assert_eq!(r["temperature"], 0.0);
    }
    for r in &top_down {
        assert!(text_of(r).contains("m/s"), "the verbalized expert trajectory: {}", text_of(r));
    }
    for r in &summary_reqs {
        assert_eq!(images_of(r), 0, "the summary is text only");
    }
    let reqs = all;
    // --rounds 1: one request per frame, no expert in it.
    let n = reqs.len();
    ok(&["-q", "reflect", "--input", &d("frames/training_*"), "--out", &d("single.jsonl"), "--endpoint", &server.base, "--max-tokens", "4", "--rounds", "1", "--limit", "2"]);
    let reqs = lines(Path::new(&log));
    assert_eq!(reqs.len(), n + 2);
    assert!(reqs[n..].iter().all(|r| !text_of(r).contains("expert") && text_of(r).contains("From the camera images")));
    assert!(lines(&dir.join("single.jsonl")).iter().all(|r| r["prompt_version"] == "reflect-v1/rounds-1"));
    // A test split (frames without a future): one round needs no expert and covers them, with an
    // empty waypoints_text; three rounds have nothing to reflect on and say so.
    let test_shard = dir.join("test_00000.tfrecord");
    let first = std::fs::read_dir(dir.join("frames")).unwrap().map(|e| e.unwrap().path()).find(|p| p.to_string_lossy().contains("training_")).unwrap();
    let mut reader = ogd_data::tfrecord::TfRecordReader::open(&first).unwrap();
    let mut writer = ogd_data::tfrecord::TfRecordWriter::create(&test_shard).unwrap();
    for _ in 0..2 {
        let mut frame = ogd_data::frame::E2eFrame::decode(&reader.next_record().unwrap().unwrap().data).unwrap();
        frame.future = Default::default();
        writer.write(&frame.encode()).unwrap();
    }
    writer.finish().unwrap();
    let shard = test_shard.display().to_string();
    ok(&["-q", "reflect", "--input", &shard, "--out", &d("test-single.jsonl"), "--endpoint", &server.base, "--max-tokens", "4", "--rounds", "1"]);
    let recs = lines(&dir.join("test-single.jsonl"));
    assert_eq!(recs.len(), 2, "both test frames: {recs:?}");
    assert!(recs.iter().all(|r| r["waypoints_text"] == "" && !r["reasoning"].as_str().unwrap().is_empty()), "{recs:?}");
    let o = ok(&["reflect", "--input", &shard, "--out", &d("test-three.jsonl"), "--endpoint", &server.base, "--max-tokens", "4"]);
    let summary = String::from_utf8_lossy(&o.stderr);
    assert!(summary.contains("0 frames written, 0 failed, 2 without an expert trajectory"), "{summary}");
    drop(server);
}

#[test]
fn reflect_survives_a_faulty_server_and_retries_what_failed() {
    let (dir, d) = setup("faults", 4);
    {
        // 429s, 500s, slow (past the client's timeout) and malformed replies: all retried.
        let server = serve(&dir.join("student"), &["--faults", "429=0.15,500=0.1,slow=0.05,malformed=0.1,slow_ms=2500,seed=7"]);
        // 40% of attempts fail: twenty attempts leave a request unanswered with odds of 1e-8.
        let o = ok(&reflect_args(&d, &server.base, &["--timeout-s", "1.5", "--attempts", "20", "--backoff-ms", "5"]));
        let summary = String::from_utf8_lossy(&o.stderr);
        assert!(summary.contains("4 frames written, 0 failed"), "{summary}");
        let retries: u64 = summary.split(" retries").next().and_then(|s| s.rsplit('(').next()).and_then(|s| s.trim().parse().ok()).unwrap_or(0);
        assert!(retries > 0, "faults were met and retried: {summary}");
    }
    {
        // One attempt each: frames fail, are counted and listed; --retry-failed finishes them alone.
        let server = serve(&dir.join("student"), &["--faults", "429=0.3,500=0.3,seed=3"]);
        let mut args = reflect_args(&d, &server.base, &["--attempts", "1"]);
        args[5] = d("second.jsonl");
        let o = run(&args, &[]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "frames failed, so the run fails: {err}");
        let failed: usize = err.split(" failed,").next().and_then(|s| s.rsplit(", ").next()).and_then(|s| s.trim().parse().ok()).expect("a failed count");
        assert!(failed > 0 && err.contains("--retry-failed"), "{err}");
        let listed = lines(&dir.join("second.jsonl.failed.jsonl"));
        assert_eq!(listed.len(), failed);
        let written = lines(&dir.join("second.jsonl")).len();
        assert_eq!(written + failed, 4);
        drop(server);
        let server = serve(&dir.join("student"), &[]);
        let mut args = reflect_args(&d, &server.base, &["--retry-failed"]);
        args[5] = d("second.jsonl");
        let o = ok(&args);
        let summary = String::from_utf8_lossy(&o.stderr);
        assert!(summary.contains(&format!("{failed} frames written, 0 failed")), "{summary}");
        assert_eq!(lines(&dir.join("second.jsonl")).len(), 4);
        assert!(lines(&dir.join("second.jsonl.failed.jsonl")).is_empty(), "nothing left failed");
    }
}

/// POST `body` to `path` of the server at `base` (HTTP/1.0); (status, body, seconds taken).
fn post(base: &str, path: &str, body: &str) -> (u16, String, f64) {
    let addr = base.trim_start_matches("http://").trim_end_matches("/v1").to_string();
    let t = Instant::now();
    let mut s = std::net::TcpStream::connect(&addr).unwrap();
    let head = format!("POST /v1{path} HTTP/1.0\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n", body.len());
    std::io::Write::write_all(&mut s, head.as_bytes()).unwrap();
    std::io::Write::write_all(&mut s, body.as_bytes()).unwrap();
    let mut reply = String::new();
    std::io::Read::read_to_string(&mut s, &mut reply).unwrap();
    let status = reply.split(' ').nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = reply.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();
    (status, body, t.elapsed().as_secs_f64())
}

/// A request whose text alone exceeds the model's context is refused before it reaches the worker,
/// and a normal request sent while it is in flight is answered about as fast as on an idle server
/// (issue 34, 4: a 20 MB request was tokenized on the worker and held the others up for seconds).
#[test]
fn a_huge_request_does_not_stall_the_server() {
    let (dir, _d) = setup("huge", 1);
    let server = serve(&dir.join("student"), &[]);
    let ask = |text: &str| serde_json::json!({"messages": [{"role": "user", "content": text}], "max_tokens": 4, "temperature": 0}).to_string();
    let normal = ask("Describe the road ahead.");
    let mut idle = Vec::new();
    for _ in 0..5 {
        let (status, body, secs) = post(&server.base, "/chat/completions", &normal);
        assert_eq!(status, 200, "{body}");
        idle.push(secs);
    }
    idle.sort_by(f64::total_cmp);
    let idle = idle[2];
    let huge = ask(&"the road ahead is clear and ".repeat(20 << 20 >> 5));
    assert!(huge.len() > 20 << 20 >> 1, "a request of more than 10 MB");
    let base = server.base.clone();
    let big = std::thread::spawn(move || post(&base, "/chat/completions", &huge));
    std::thread::sleep(Duration::from_millis(50));
    let (status, body, busy) = post(&server.base, "/chat/completions", &normal);
    assert_eq!(status, 200, "{body}");
    let (big_status, big_body, big_secs) = big.join().unwrap();
    assert_eq!(big_status, 400, "{big_body}");
    assert!(big_body.contains("beyond the model's context of 4096 tokens"), "{big_body}");
    // 1.5x an idle server's latency, and 0.2 s for a shared CI machine's noise.
    assert!(busy <= 1.5 * idle + 0.2, "a normal request took {busy:.3} s beside the huge one (idle {idle:.3} s; the huge one {big_secs:.3} s)");
    drop(server);
}

/// Five requests (greedy and seeded) to `server`, each alone and then all together: each gets the
/// text and usage it gets alone, and the greedy answer to `prompts[2]` equals `ogd generate`'s.
/// Returns the prompts.
fn five_requests_together_equal_alone(server: &Server, d: &dyn Fn(&str) -> String) -> [&'static str; 5] {
    let ask = |text: &str, max: u32, temperature: f64, seed: u64| serde_json::json!({"messages": [{"role": "user", "content": text}], "max_tokens": max, "temperature": temperature, "seed": seed}).to_string();
    let answer = |(status, body, _): (u16, String, f64)| -> Value {
        assert_eq!(status, 200, "{body}");
        serde_json::from_str(&body).unwrap()
    };
    let prompts = ["Describe the road ahead.", "Is the lane clear?", "What should the car do next, with the truck on the left and the light ahead?", "Speed?", "Any pedestrians near the crossing?"];
    let reqs: Vec<String> = prompts.iter().enumerate().map(|(i, p)| if i % 2 == 0 { ask(p, 20 + i as u32, 0.0, 0) } else { ask(p, 14 + i as u32, 0.8, 7 + i as u64) }).collect();
    let alone: Vec<Value> = reqs.iter().map(|r| answer(post(&server.base, "/chat/completions", r))).collect();
    let want: Value = serde_json::from_slice(&ok(&["-q", "generate", "--model", &d("student"), "--prompt", prompts[2], "--max-tokens", "22", "--json"]).stdout).unwrap();
    assert_eq!(alone[2]["choices"][0]["message"]["content"], want["text"], "the running batch against `ogd generate`, greedy");
    let together: Vec<_> = reqs
        .iter()
        .cloned()
        .map(|r| {
            let base = server.base.clone();
            std::thread::spawn(move || post(&base, "/chat/completions", &r))
        })
        .collect();
    for (i, h) in together.into_iter().enumerate() {
        let got = answer(h.join().unwrap());
        assert_eq!(got["choices"][0]["message"]["content"], alone[i]["choices"][0]["message"]["content"], "request {i} beside four others against alone");
        assert_eq!(got["usage"], alone[i]["usage"], "request {i}");
    }

    prompts
}

/// `--prefill-chunk 16`: newcomers' prompts prefilled 16 tokens a step beside the running rows give
/// the answers whole prefill gives ([`five_requests_together_equal_alone`]).
#[test]
fn chunked_prefill_gives_each_request_its_text_alone() {
    let (dir, d) = setup("chunked", 1);
    let server = serve(&dir.join("student"), &["--batching", "continuous", "--max-batch", "3", "--max-context", "2048", "--prefill-chunk", "16"]);
    five_requests_together_equal_alone(&server, &d);
    drop(server);
    // Each chunk in the running rows' step (`--mixed-prefill`): the same answers.
    let server = serve(&dir.join("student"), &["--batching", "continuous", "--max-batch", "3", "--max-context", "2048", "--prefill-chunk", "16", "--mixed-prefill"]);
    five_requests_together_equal_alone(&server, &d);
}

/// `--batching continuous` (issue 38): requests sent together, more than the running batch's rows,
/// greedy and seeded, get the text each gets alone (and the greedy one `ogd generate`'s); a short
/// request sent while a long one runs joins it at a token boundary and ends first (static batches
/// would make it wait for the long one's batch).
#[test]
fn continuous_batching_gives_each_request_its_text_alone() {
    let (dir, d) = setup("continuous", 1);
    let server = serve(&dir.join("student"), &["--batching", "continuous", "--max-batch", "3", "--max-context", "2048"]);
    let prompts = five_requests_together_equal_alone(&server, &d);
    let ask = |text: &str, max: u32| serde_json::json!({"messages": [{"role": "user", "content": text}], "max_tokens": max, "temperature": 0.0, "seed": 0}).to_string();
    let answer = |(status, body, _): (u16, String, f64)| -> Value {
        assert_eq!(status, 200, "{body}");
        serde_json::from_str(&body).unwrap()
    };

    // A short request sent while a long one streams (its first piece already out, so it is
    // running) joins the running batch and ends first.
    let addr = server.base.trim_start_matches("http://").trim_end_matches("/v1").to_string();
    let long = serde_json::json!({"messages": [{"role": "user", "content": prompts[0]}], "max_tokens": 1500, "temperature": 0, "stream": true}).to_string();
    let (running_tx, running_rx) = std::sync::mpsc::channel();
    let t0 = Instant::now();
    let streamer = std::thread::spawn(move || {
        let mut s = std::net::TcpStream::connect(&addr).unwrap();
        let head = format!("POST /v1/chat/completions HTTP/1.0\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n", long.len());
        std::io::Write::write_all(&mut s, head.as_bytes()).unwrap();
        std::io::Write::write_all(&mut s, long.as_bytes()).unwrap();
        let (mut seen, mut buf, mut told) = (Vec::new(), [0u8; 4096], false);
        loop {
            let n = std::io::Read::read(&mut s, &mut buf).unwrap();
            if n == 0 {
                break;
            }
            seen.extend_from_slice(&buf[..n]);
            if !told && String::from_utf8_lossy(&seen).contains("\"content\"") {
                running_tx.send(()).unwrap();
                told = true;
            }
        }
        (String::from_utf8_lossy(&seen).into_owned(), t0.elapsed())
    });
    running_rx.recv_timeout(Duration::from_secs(120)).expect("the long request streamed no text");
    let short = answer(post(&server.base, "/chat/completions", &ask(prompts[3], 3)));
    let short_done = t0.elapsed();
    let (stream, long_done) = streamer.join().unwrap();
    assert!(stream.contains("\"completion_tokens\":1500"), "the long request runs to its 1500 tokens: {}", &stream[stream.len().saturating_sub(400)..]);
    assert_eq!(short["usage"]["completion_tokens"], 3, "{short}");
    assert!(short_done < long_done, "the short request ended at {short_done:?}, after the long one ({long_done:?}) it was sent beside: it did not join the running batch");
    drop(server);
}

/// Continuous batching with one row: a streaming client that leaves after its first piece frees the
/// row at the next token, so the next request is answered in about its own time, not after the one
/// that left would have ended.
#[test]
fn a_client_that_leaves_frees_its_row() {
    let (dir, _d) = setup("leaves", 1);
    let server = serve(&dir.join("student"), &["--batching", "continuous", "--max-batch", "1", "--max-context", "1200"]);
    let ask = |max: u32, stream: bool| serde_json::json!({"messages": [{"role": "user", "content": "Describe the road ahead."}], "max_tokens": max, "temperature": 0, "stream": stream}).to_string();
    let (status, body, long_alone) = post(&server.base, "/chat/completions", &ask(900, false));
    assert_eq!(status, 200, "{body}");
    let (_, _, short_alone) = post(&server.base, "/chat/completions", &ask(3, false));
    // The same long request streamed, read up to its first piece, and the connection closed.
    let addr = server.base.trim_start_matches("http://").trim_end_matches("/v1").to_string();
    let mut s = std::net::TcpStream::connect(&addr).unwrap();
    let body = ask(900, true);
    let head = format!("POST /v1/chat/completions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n", body.len());
    std::io::Write::write_all(&mut s, head.as_bytes()).unwrap();
    std::io::Write::write_all(&mut s, body.as_bytes()).unwrap();
    let mut seen = Vec::new();
    let mut buf = [0u8; 4096];
    while !String::from_utf8_lossy(&seen).contains("\"content\"") {
        let n = std::io::Read::read(&mut s, &mut buf).unwrap();
        assert!(n > 0, "the stream ended before its first piece: {}", String::from_utf8_lossy(&seen));
        seen.extend_from_slice(&buf[..n]);
    }
    drop(s);
    let (status, body, short_after) = post(&server.base, "/chat/completions", &ask(3, false));
    assert_eq!(status, 200, "{body}");
    assert!(short_after < 0.5 * long_alone, "after a client left, a 3-token request took {short_after:.3} s (alone {short_alone:.3} s; the request that left takes {long_alone:.3} s): its row was not freed");
    drop(server);
}
