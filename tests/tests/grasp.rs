//! Grasp trials, slip detection and experiments through the API on the simulated lab, as an
//! experiment script would use them. Needs ONNX Runtime (`ORT_DYLIB_PATH`, set by
//! scripts/test.sh) for the slip detector.

use std::time::{Duration, Instant};

use pptac_tests::LabServer;
use serde_json::{Value, json};

/// One trial test at a time: each runs a debug server through a trial of tens of seconds, and
/// four at once on two cores (beside the other test binaries) made them minutes.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

async fn wait_until_done(lab: &LabServer, path: &str, timeout: Duration) -> Value {
    let deadline = Instant::now() + timeout;
    loop {
        let (status, record) = lab.get(path).await;
        assert_eq!(status, 200, "GET {path}: {record}");
        if record["status"] != "running" {
            return record;
        }
        assert!(Instant::now() < deadline, "{path} still running: {record}");
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

#[tokio::test]
async fn a_force_tracking_grasp_picks_up_paper_on_the_simulated_lab() {
    let _turn = ONE_AT_A_TIME.lock().await;
    let lab = LabServer::start(&[]);
    let health = lab.get("/api/health").await.1;
    assert_eq!(
        health["slip_detection"]["available"], true,
        "slip detection should run with the committed model: {health}"
    );
    let (status, started) = lab
        .post(
            "/api/grasp",
            json!({"controller": "force_tracking", "material": "paper", "terrain": {"kind": "plane"}}),
        )
        .await;
    assert_eq!(status, 200, "{started}");
    let id = started["trial"].as_str().unwrap().to_owned();
    // One trial at a time.
    let (status, refused) = lab
        .post("/api/grasp", json!({"controller": "force_tracking"}))
        .await;
    assert_eq!(status, 409, "{refused}");
    let record =
        wait_until_done(&lab, &format!("/api/trials/{id}"), Duration::from_secs(120)).await;
    let phases: Vec<&str> = record["phases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|phase| phase["phase"].as_str().unwrap())
        .collect();
    for phase in [
        "approach", "descend", "close", "pinch", "squeeze", "lift", "hold",
    ] {
        assert!(
            phases.contains(&phase),
            "phase {phase} missing: {phases:?}; the trial: {}",
            record["verdict"]
        );
    }
    assert_eq!(record["success"], true, "{record}");
    assert_eq!(record["sim_outcome"]["pinched"], true, "{record}");
    assert!(record["sim_outcome"]["lifted_m"].as_f64().unwrap() > 0.03);
    let recording = record["recording"]
        .as_str()
        .expect("the trial records itself");
    let (status, manifest) = lab.get(&format!("/api/recordings/{recording}")).await;
    assert_eq!(status, 200, "{manifest}");
    let events = lab.get("/api/events").await.1;
    let kinds: Vec<&str> = events
        .as_array()
        .unwrap()
        .iter()
        .map(|event| event["kind"].as_str().unwrap())
        .collect();
    assert!(kinds.contains(&"grasp_phase") && kinds.contains(&"grasp_verdict"));
    let (status, list) = lab.get("/api/trials").await;
    assert_eq!(status, 200);
    assert_eq!(list.as_array().unwrap().len(), 1);
    lab.stop();
}

#[tokio::test]
async fn a_slipping_fingertip_is_detected_live_and_raises_the_target_depth() {
    let _turn = ONE_AT_A_TIME.lock().await;
    let lab = LabServer::start(&[]);
    // The sheet under the index dome slides at 40 mm/s whenever the dome touches it.
    let (status, body) = lab
        .post(
            "/api/sim/faults",
            json!({"slip_mm_s": [null, [40.0, 0.0], null, null]}),
        )
        .await;
    assert_eq!(status, 200, "{body}");
    let (status, started) = lab
        .post("/api/grasp", json!({"controller": "force_tracking"}))
        .await;
    assert_eq!(status, 200, "{started}");
    let id = started["trial"].as_str().unwrap().to_owned();
    // Time each sensor spends in slip, sampled from /api/state while the trial runs.
    let mut in_slip = [0u32; 4];
    let deadline = Instant::now() + Duration::from_secs(120);
    let record = loop {
        let (status, record) = lab.get(&format!("/api/trials/{id}")).await;
        assert_eq!(status, 200, "{record}");
        if record["status"] != "running" {
            break record;
        }
        assert!(Instant::now() < deadline, "trial still running: {record}");
        let state = lab.state().await;
        for (sensor, slipping) in in_slip.iter_mut().enumerate() {
            *slipping += u32::from(state["sensors"][sensor]["slip"] == true);
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let events = lab.get("/api/events").await.1;
    let slips: Vec<&Value> = events
        .as_array()
        .unwrap()
        .iter()
        .filter(|event| event["kind"] == "slip")
        .collect();
    assert!(
        slips.iter().any(|event| event["data"]["sensor"] == "index"),
        "no slip event of the index: {slips:?}; trial {record}"
    );
    // The detector is not perfect (docs/slip.md: brief false alarms when the sheet folds
    // into the pinch or a dome lets go fast): the forced index slip must be where it sees
    // slip longest. Onset counts would not do: a held slip is one event, flicker many.
    eprintln!("state samples in slip (thumb, index, middle, ring): {in_slip:?}");
    let index = in_slip[1];
    for (other, name) in [(0, "thumb"), (2, "middle"), (3, "ring")] {
        assert!(
            index > 2 * in_slip[other],
            "samples in slip: index {index} vs {name} {}: {in_slip:?}; {slips:?}",
            in_slip[other]
        );
    }
    assert!(record["slip_count"].as_u64().unwrap() >= 1, "{record}");
    assert!(
        record["final_target_depth_mm"].as_f64().unwrap() > 1.5,
        "the target depth is raised on slip: {record}"
    );
    let state = lab.state().await;
    assert!(state["sensors"][1]["p_slip"].is_number(), "{state}");
    lab.stop();
}

#[tokio::test]
async fn a_two_trial_experiment_returns_a_table() {
    let _turn = ONE_AT_A_TIME.lock().await;
    let lab = LabServer::start(&[]);
    let (status, bad) = lab
        .post("/api/experiments", json!({"trials_per_cell": 0}))
        .await;
    assert_eq!(status, 400, "{bad}");
    let (status, started) = lab
        .post(
            "/api/experiments",
            json!({
                "controllers": ["force_tracking"],
                "materials": ["paper"],
                "terrains": [{"kind": "plane"}],
                "trials_per_cell": 2
            }),
        )
        .await;
    assert_eq!(status, 200, "{started}");
    assert_eq!(started["total_trials"], 2);
    let id = started["id"].as_str().unwrap().to_owned();
    let record = wait_until_done(
        &lab,
        &format!("/api/experiments/{id}"),
        Duration::from_secs(240),
    )
    .await;
    assert_eq!(record["status"], "done", "{record}");
    let cells = record["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 1);
    assert_eq!(cells[0]["trials"], 2);
    assert_eq!(cells[0]["controller"], "force_tracking");
    assert_eq!(cells[0]["successes"], 2, "{record}");
    let csv = reqwest::get(format!("{}/api/experiments/{id}/results.csv", lab.url))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 2, "{csv}");
    assert!(
        lines[1].starts_with("force_tracking,paper,plane,1,2,2,1.000"),
        "{csv}"
    );
    lab.stop();
}

#[test]
fn pptac_experiment_runs_a_protocol_without_a_server() {
    let data = pptac_tests::TempDir::new("experiment-cli");
    let run = |args: &[&str]| {
        std::process::Command::new(pptac_tests::pptac_binary())
            .arg("experiment")
            .args(args)
            .arg("--data")
            .arg(data.path())
            .output()
            .expect("run pptac experiment")
    };
    let bad = run(&["--trials-per-cell", "0"]);
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("trials_per_cell"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    let bad = run(&["--settings", r#"{"policy_execute_frames": 9}"#]);
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("settings.policy_execute_frames"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    let force_tracking_on_paper = |extra: &[&str]| {
        let output = run(&[
            &[
                "--controllers",
                "force_tracking",
                "--materials",
                "paper",
                "--trials-per-cell",
                "1",
            ],
            extra,
        ]
        .concat());
        let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
        assert!(
            output.status.success(),
            "{stdout}\n{}",
            String::from_utf8_lossy(&output.stderr)
        );
        let rows: Vec<String> = stdout
            .lines()
            .filter(|line| line.starts_with("force_tracking,paper,"))
            .map(str::to_owned)
            .collect();
        let terrains: Vec<&str> = rows
            .iter()
            .map(|row| row.split(',').nth(2).unwrap())
            .collect();
        assert_eq!(terrains, ["plane", "slope", "book", "spline"], "{stdout}");
        rows
    };
    // Drawn scenes (the default): whatever they give, any trial runs again from the record.
    force_tracking_on_paper(&[]);
    let replay = run(&["replay", "experiment-000001", "--trial", "3"]);
    let replayed = String::from_utf8_lossy(&replay.stdout);
    assert!(
        replay.status.success() && replayed.contains("the replay gives what the record says"),
        "{replayed}\n{}",
        String::from_utf8_lossy(&replay.stderr)
    );
    assert!(replayed.contains(r#""kind":"spline""#), "{replayed}");
    let missing = run(&["replay", "experiment-000001", "--trial", "4"]);
    assert!(!missing.status.success());
    // The nominal scenes, every trial alike, sensed by the oracle.
    let rows = force_tracking_on_paper(&["--fixed-scenes", "--sensing", "oracle"]);
    assert!(
        rows.iter().all(|row| row.contains(",1,1,1.000,")),
        "force tracking picks up paper on every nominal terrain: {rows:?}"
    );
    // The records stay in the data folder, where `pptac serve` lists them, and say how their
    // trials sensed: the cameras, pipeline and slip network unless told otherwise.
    let sensing_of = |id: &str| {
        let file = data.path().join(format!("experiments/{id}.json"));
        let text = std::fs::read_to_string(&file).expect("the record is kept");
        let record: Value = serde_json::from_str(&text).expect("a JSON record");
        record["sensing"].as_str().map(str::to_owned)
    };
    assert_eq!(sensing_of("experiment-000001").as_deref(), Some("pipeline"));
    assert_eq!(sensing_of("experiment-000002").as_deref(), Some("oracle"));
    let bad = run(&["--sensing", "psychic"]);
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("sensing"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}

#[tokio::test]
async fn an_experiment_trials_scene_and_seed_run_on_the_live_lab() {
    let _turn = ONE_AT_A_TIME.lock().await;
    let lab = LabServer::start(&[]);
    let scene = json!({
        "terrain": {"kind": "book", "edge_x_m": 0.01, "yaw_deg": 10.0},
        "sheet": {"material": "cloth", "layers": 1, "size_m": [0.297, 0.21],
                  "centre_m": [0.01, -0.005], "yaw_deg": -7.0,
                  "friction_fingertip": 0.9, "friction_terrain": 0.55},
        "hand_start": {"offset_m": [0.004, 0.002], "yaw_deg": 3.0},
    });
    let (status, refused) = lab
        .post(
            "/api/grasp",
            json!({"controller": "force_tracking", "scene": scene, "material": "paper"}),
        )
        .await;
    assert_eq!(status, 400, "a scene and a material at once: {refused}");
    let (status, refused) = lab
        .post(
            "/api/grasp",
            json!({"controller": "force_tracking", "scene": {"hand_start": {"yaw_deg": 90}}}),
        )
        .await;
    assert_eq!(status, 400, "{refused}");
    assert!(
        refused["detail"].to_string().contains("hand_start.yaw_deg"),
        "{refused}"
    );
    let (status, started) = lab
        .post(
            "/api/grasp",
            json!({"controller": "force_tracking", "scene": scene, "seed": 42, "record": false}),
        )
        .await;
    assert_eq!(status, 200, "{started}");
    let trial = format!(
        "/api/trials/{}",
        started["trial"].as_str().expect("trial id")
    );
    let (status, record) = lab.get(&trial).await;
    assert_eq!(status, 200, "{record}");
    assert_eq!(record["seed"], 42);
    assert_eq!(
        record["scene"], scene,
        "the record keeps the scene as given"
    );
    let (status, _) = lab.post("/api/grasp/abort", json!({})).await;
    assert_eq!(status, 200);
    wait_until_done(&lab, &trial, Duration::from_secs(30)).await;
    lab.stop();
}
