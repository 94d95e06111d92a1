//! The OpenAPI description is generated from the handlers; `docs/openapi.json` must match it
//! (rewrite it with `PPTAC_UPDATE_OPENAPI=1 cargo test -p pptac-tests --test openapi`).

use pptac_tests::LabServer;
use serde_json::Value;

#[tokio::test]
async fn docs_openapi_json_is_the_servers_description() {
    let lab = LabServer::start(&[]);
    let (status, spec) = lab.get("/api/openapi.json").await;
    assert_eq!(status, 200);
    let committed_path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/openapi.json");
    if std::env::var_os("PPTAC_UPDATE_OPENAPI").is_some() {
        std::fs::write(
            &committed_path,
            serde_json::to_string_pretty(&spec).unwrap() + "\n",
        )
        .unwrap();
    }
    let committed: Value =
        serde_json::from_str(&std::fs::read_to_string(&committed_path).unwrap()).unwrap();
    assert!(
        committed == spec,
        "docs/openapi.json is stale: rerun with PPTAC_UPDATE_OPENAPI=1 and commit the result"
    );

    // Every described path is served: plain GETs answer 200, the others are at least routed.
    let paths = spec["paths"].as_object().unwrap();
    for expected in [
        "/api/health",
        "/api/state",
        "/api/config",
        "/api/estop",
        "/api/hand/goal",
        "/api/sim/scene",
    ] {
        assert!(
            paths.contains_key(expected),
            "{expected} missing from the description"
        );
    }
    for (path, methods) in paths {
        if path.contains('{') {
            continue;
        }
        if methods.get("get").is_some() {
            assert_eq!(lab.get(path).await.0, 200, "GET {path}");
        } else {
            let (status, _) = lab.post_raw(path, "{}", false).await;
            assert_ne!(status, 404, "{path} is described but not routed");
        }
    }
}
