//! `navsim` as a user runs it: real processes, real files, the output contracts.

use std::path::PathBuf;
use std::process::{Command, Output, Stdio};

fn navsim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_navsim"))
        .args(args)
        .output()
        .expect("navsim runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8(o.stdout.clone()).unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8(o.stderr.clone()).unwrap()
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("navsim-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn write(dir: &std::path::Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.to_string_lossy().into_owned()
}

#[test]
fn a_report_into_a_pipe_whose_reader_has_gone_ends_quietly() {
    use std::os::unix::process::ExitStatusExt;
    // `navsim fuzzy --table | head -0`: the reader is gone before the first line.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let child = Command::new(env!("CARGO_BIN_EXE_navsim"))
        .args(["fuzzy", "--table"])
        .stdout(writer)
        .stderr(Stdio::piped())
        .spawn()
        .expect("navsim runs");
    let o = child.wait_with_output().unwrap();
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
    assert_eq!(
        o.status.signal(),
        Some(libc::SIGPIPE),
        "{:?} {}",
        o.status,
        stderr(&o)
    );
}

#[test]
fn fuzzy_prints_the_crisp_output_alone() {
    let o = navsim(&["fuzzy", "--de", "-99", "--dgamma", "-99", "--dtheta", "-99"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 1);
    let y: f64 = lines[0].parse().unwrap();
    assert!((y - 2.5 / 3.0).abs() < 1e-6, "{y}");
    let o = navsim(&[
        "fuzzy", "--de", "99", "--dgamma", "-99", "--dtheta", "99", "--spec", "strict",
    ]);
    assert!((stdout(&o).trim().parse::<f64>().unwrap() + 0.5).abs() < 1e-6);
}

#[test]
fn fuzzy_table_prints_the_eight_corners() {
    let o = navsim(&["fuzzy", "--table"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    let mut lines = out.lines();
    assert_eq!(lines.next(), Some("de\tdgamma\tdtheta\toutput"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split('\t').map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 8);
    for r in &rows {
        let bad = r[..3].iter().filter(|x| **x > 0.0).count();
        let want = [2.5 / 3.0, 0.5, -0.5, -2.5 / 3.0][bad];
        assert!((r[3] - want).abs() < 1e-6, "{r:?}");
    }
}

#[test]
fn fuzzy_rejects_a_bad_spec_with_status_2() {
    let dir = temp_dir("fuzzy");
    let spec = write(
        &dir,
        "bad.toml",
        &sim_core::reward::PAPER_FUZZY_TOML.replace("then = \"Perfect\"", "then = \"Superb\""),
    );
    let o = navsim(&["fuzzy", "--table", "--spec", &spec]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("no set `Superb`"), "{}", stderr(&o));
    let o = navsim(&["fuzzy", "--de", "1"]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "clap usage errors are status 2 as well"
    );
}

const SCENARIO: &str = r#"{"env": 4, "robot": [-2.0, -1.0, 0.3], "goal": [1.5, 1.0],
  "dynamic": [[0.6, 1], [0.8, -1]], "noise": 0.015, "seed": 7,
  "actions": [[1, 0], [1, 0.2], [1, 0.2], [0.5, 0], [0, -1], [0, -1], [1, 1], [1, 1], [0, 0], [0, 0]]}"#;

#[test]
fn replay_prints_one_json_object_per_step_and_is_deterministic() {
    let dir = temp_dir("replay");
    let path = write(&dir, "s.json", SCENARIO);
    let a = navsim(&["replay", &path]);
    assert!(a.status.success(), "{}", stderr(&a));
    let b = navsim(&["replay", &path]);
    assert_eq!(a.stdout, b.stdout, "same scenario, same output");
    let lines: Vec<serde_json::Value> = stdout(&a)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 10);
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l["k"], i as u64 + 1);
        assert_eq!(l["state"].as_array().unwrap().len(), 11);
        assert_eq!(l["pose"].as_array().unwrap().len(), 3);
        for key in ["gamma", "theta", "reward_fuzzy", "reward_classic"] {
            assert!(l[key].is_number(), "{key}");
        }
        assert_eq!(l["outcome"], "running");
        assert_eq!(l["dynamic"].as_array().unwrap().len(), 2);
    }
    // Vx after the first action is 0.05 m/s, then 0.1, 0.15 …
    assert!((lines[0]["state"][5].as_f64().unwrap() - 0.05).abs() < 1e-6);
    assert!((lines[2]["state"][5].as_f64().unwrap() - 0.15).abs() < 1e-6);
    // Reading from standard input gives the same result.
    let mut child = Command::new(env!("CARGO_BIN_EXE_navsim"))
        .args(["replay", "-"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write;
    child
        .stdin
        .take()
        .unwrap()
        .write_all(SCENARIO.as_bytes())
        .unwrap();
    assert_eq!(child.wait_with_output().unwrap().stdout, a.stdout);
}

#[test]
fn replay_stops_at_the_first_terminal_step() {
    let dir = temp_dir("terminal");
    // Straight at the static obstacle 1 m ahead, at full speed: it crashes long before the
    // 200 actions run out.
    let actions = vec!["[1, 0]"; 200].join(", ");
    let s = format!(
        r#"{{"env": 1, "robot": [-1.0, 0.0, 0.0], "goal": [1.0, 0.0], "actions": [{actions}]}}"#
    );
    let path = write(&dir, "crash.json", &s);
    let o = navsim(&["replay", &path]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(lines.len() < 200);
    let last = lines.last().unwrap();
    assert_eq!(last["outcome"], "crashed");
    assert_eq!(last["reward_fuzzy"], -1000.0);
    assert!(
        lines[..lines.len() - 1]
            .iter()
            .all(|l| l["outcome"] == "running")
    );
}

#[test]
fn bad_scenarios_exit_2_and_name_the_field() {
    let dir = temp_dir("bad");
    let cases = [
        (SCENARIO.replace("\"env\": 4", "\"env\": 9"), "`env`"),
        (
            SCENARIO.replace("[-2.0, -1.0, 0.3]", "[-2.0, -1.0]"),
            "`robot`",
        ),
        (SCENARIO.replace("[1.5, 1.0]", "[15.0, 1.0]"), "`goal`"),
        (
            SCENARIO.replace("[[0.6, 1], [0.8, -1]]", "[[0.6, 1]]"),
            "`dynamic`",
        ),
        (SCENARIO.replace("[0.8, -1]", "[0.8, 0]"), "`dynamic`"),
        (
            SCENARIO.replace("[0, -1], [0, -1]", "[0, -1], [0, \"left\"]"),
            "`actions[5][1]`",
        ),
        (
            SCENARIO.replace("\"noise\": 0.015", "\"noise\": -0.1"),
            "`noise`",
        ),
        (SCENARIO.replace("\"seed\"", "\"speed\""), "`speed`"),
        ("{not json".to_string(), "`scenario`"),
    ];
    for (i, (text, field)) in cases.iter().enumerate() {
        let path = write(&dir, &format!("bad{i}.json"), text);
        let o = navsim(&["replay", &path]);
        assert_eq!(o.status.code(), Some(2), "case {i}");
        assert!(
            stderr(&o).contains(field),
            "case {i}: expected {field} in {}",
            stderr(&o)
        );
        assert!(o.stdout.is_empty());
    }
    let o = navsim(&["replay", "/nonexistent/scenario.json"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("/nonexistent/scenario.json"));
}

#[test]
fn bad_config_files_exit_2_and_name_the_key() {
    let dir = temp_dir("config");
    let cfg = write(&dir, "c.toml", "[world.lidar]\nbeams = 361\n");
    let o = navsim(&["eval", "--episodes", "1", "--config", &cfg]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("lidar.beams"), "{}", stderr(&o));
    let cfg = write(&dir, "d.toml", "[world]\ndtt = 0.1\n");
    let o = navsim(&["eval", "--episodes", "1", "--config", &cfg]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("dtt"), "{}", stderr(&o));
    // The shipped default config parses and changes nothing.
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/default.toml");
    let a = navsim(&["eval", "--episodes", "3", "--json", "--config", shipped]);
    let b = navsim(&["eval", "--episodes", "3", "--json"]);
    assert!(a.status.success(), "{}", stderr(&a));
    assert_eq!(a.stdout, b.stdout);
}

#[test]
fn bench_json_reports_steps_per_second() {
    let o = navsim(&[
        "bench", "--env", "4", "--envs", "8", "--steps", "20000", "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(v["env"], 4);
    assert_eq!(v["steps"], 20000);
    assert!(v["steps_per_second"].as_f64().unwrap() > 0.0);
    assert_eq!(v["noise_std"].as_f64().unwrap() as f32, 0.015);
    let o = navsim(&["bench", "--env", "5"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn eval_prints_table4_figures() {
    let o = navsim(&[
        "eval",
        "--controller",
        "baseline",
        "--env",
        "1",
        "--episodes",
        "20",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    let t = &v["table4"];
    let (c, a, to) = (
        t["crashed"].as_i64().unwrap(),
        t["arrived"].as_i64().unwrap(),
        t["timeouts"].as_i64().unwrap(),
    );
    assert_eq!(c + a + to, 20);
    assert_eq!(t["score"].as_i64().unwrap(), a - c);
    assert!(a > 0, "the baseline reaches some goals in Env 1");
    let at = &t["arrival_time"];
    assert!(at["min"].as_f64().unwrap() <= at["median"].as_f64().unwrap());
    assert!(at["median"].as_f64().unwrap() <= at["max"].as_f64().unwrap());
    // Multi-robot: one summary per robot per episode.
    let o = navsim(&[
        "eval",
        "--env",
        "4",
        "--episodes",
        "5",
        "--robots",
        "2",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(v["table4"]["episodes"], 10);
    // Text output names the figures.
    let o = navsim(&["eval", "--env", "2", "--episodes", "3"]);
    let text = stdout(&o);
    for needle in [
        "crashed",
        "arrived",
        "score",
        "arrival time (s)",
        "distance (m)",
    ] {
        assert!(text.contains(needle), "{needle} in {text}");
    }
}

/// Table 4's arrived and crashed counts of `controller` over `episodes` Env-`env` test
/// episodes of `seed`.
fn arrived_and_crashed(controller: &str, env: &str, episodes: &str, seed: &str) -> (i64, i64) {
    let o = navsim(&[
        "eval",
        "--controller",
        controller,
        "--env",
        env,
        "--episodes",
        episodes,
        "--seed",
        seed,
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(v["controller"], controller);
    let t = &v["table4"];
    (
        t["arrived"].as_i64().unwrap(),
        t["crashed"].as_i64().unwrap(),
    )
}

#[test]
fn the_detour_passes_the_orbit_the_baseline_is_caught_in() {
    // Env 2, 50 of the tuning test episodes: the baseline heads through the moving
    // obstacle's orbit and is caught in 19 (38 %); the detour's arc passes it outside and
    // is caught in 1 (docs/baseline.md).
    let (_, baseline_crashed) = arrived_and_crashed("baseline", "2", "50", "2000000");
    let (arrived, crashed) = arrived_and_crashed("detour", "2", "50", "2000000");
    assert!(
        baseline_crashed >= 10,
        "baseline crashed {baseline_crashed}"
    );
    assert!(
        crashed <= 3 && arrived >= 46,
        "detour {arrived} arrived, {crashed} crashed"
    );
}

#[test]
fn render_writes_png_and_svg() {
    let dir = temp_dir("render");
    let stem = dir.join("env4");
    let o = navsim(&[
        "render",
        "--controller",
        "baseline",
        "--env",
        "4",
        "--seed",
        "3",
        "--out",
        stem.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let png = std::fs::read(stem.with_extension("png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    assert!(
        png.len() > 20_000,
        "a real figure, not an empty canvas: {} bytes",
        png.len()
    );
    let svg = std::fs::read_to_string(stem.with_extension("svg")).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.contains("Sensor signals") && svg.contains("robot path")
    );
    let scenario = write(&dir, "s.json", SCENARIO);
    let o = navsim(&[
        "render",
        "--scenario",
        &scenario,
        "--out",
        dir.join("scn").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(dir.join("scn.png").exists() && dir.join("scn.svg").exists());
    // Any test episode of an eval can be drawn: `eval --seed S`'s episode N.
    let stem = dir.join("detour");
    let o = navsim(&[
        "render",
        "--controller",
        "detour",
        "--env",
        "2",
        "--seed",
        "2000000",
        "--episode",
        "59",
        "--out",
        stem.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let svg = std::fs::read_to_string(stem.with_extension("svg")).unwrap();
    assert!(
        svg.contains("detour controller, seed 2000000, episode 59"),
        "the title names the controller and the episode"
    );
}
