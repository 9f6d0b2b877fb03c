//! `deploy/k8s`: the training Job's manifests are valid Kubernetes objects that fit
//! together (a schema check of what the job needs: there is no kubectl on CI), and the
//! command line each pod runs is one `occ train` accepts, run here up to its rendezvous.
//! Where kubectl is installed, `kubectl kustomize` must render the folder too.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde_json::Value;

fn k8s_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/k8s")
}

/// Every document of every manifest, as JSON values, with the file it came from.
fn documents() -> Vec<(String, Value)> {
    let mut out = Vec::new();
    for name in ["service.yaml", "volumes.yaml", "job.yaml"] {
        let text = std::fs::read_to_string(k8s_dir().join(name)).unwrap();
        for doc in serde_yaml_ng::Deserializer::from_str(&text) {
            let v: Value = serde::Deserialize::deserialize(doc)
                .unwrap_or_else(|e| panic!("{name}: not YAML: {e}"));
            out.push((name.to_string(), v));
        }
    }
    out
}

fn str_at<'a>(v: &'a Value, path: &[&str]) -> &'a str {
    let mut at = v;
    for key in path {
        at = &at[*key];
    }
    at.as_str()
        .unwrap_or_else(|| panic!("{} is not a string in {v}", path.join(".")))
}

fn kind<'a>(docs: &'a [(String, Value)], kind: &str) -> Vec<&'a Value> {
    docs.iter()
        .filter(|(_, d)| d["kind"] == kind)
        .map(|(_, d)| d)
        .collect()
}

#[test]
fn the_training_job_its_service_and_volumes_fit_together() {
    let docs = documents();
    for (file, d) in &docs {
        for key in ["apiVersion", "kind"] {
            assert!(d[key].is_string(), "{file}: no {key}");
        }
        assert!(
            d["metadata"]["name"].is_string(),
            "{file}: no metadata.name"
        );
    }
    let jobs = kind(&docs, "Job");
    let services = kind(&docs, "Service");
    let claims = kind(&docs, "PersistentVolumeClaim");
    assert_eq!((jobs.len(), services.len(), claims.len()), (1, 1, 2));
    let (job, service) = (jobs[0], services[0]);
    assert_eq!(job["apiVersion"], "batch/v1");
    assert_eq!(service["apiVersion"], "v1");
    let job_name = str_at(job, &["metadata", "name"]);
    let service_name = str_at(service, &["metadata", "name"]);

    // one pod per rank: an Indexed Job whose pods are all up at once
    let spec = &job["spec"];
    assert_eq!(spec["completionMode"], "Indexed");
    let ranks = spec["completions"].as_u64().unwrap();
    assert_eq!(
        spec["parallelism"].as_u64(),
        Some(ranks),
        "every rank runs at once"
    );
    assert_eq!(spec["backoffLimit"], 0, "a failed rank stops the job");
    let pod = &spec["template"]["spec"];
    assert_eq!(
        pod["subdomain"], service_name,
        "pods are named under the Service"
    );
    assert!(matches!(
        pod["restartPolicy"].as_str(),
        Some("Never" | "OnFailure")
    ));

    // the headless Service selects the Job's pods and carries both ports
    assert_eq!(service["spec"]["clusterIP"], "None");
    assert_eq!(
        service["spec"]["selector"]["batch.kubernetes.io/job-name"],
        job_name
    );
    let ports: Vec<u64> = service["spec"]["ports"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["port"].as_u64().unwrap())
        .collect();

    let container = &pod["containers"][0];
    assert!(!str_at(container, &["image"]).is_empty());
    let args = container["args"][0].as_str().unwrap();
    assert!(args.contains(&format!("--world {ranks}")), "{args}");
    assert!(args.contains("--rank ${JOB_COMPLETION_INDEX}"), "{args}");
    let coordinator = format!("{job_name}-0.{service_name}:{}", ports[0]);
    assert!(
        args.contains(&format!("--coordinator {coordinator}")),
        "{args}"
    );
    assert!(
        args.contains(&format!("--data-port {}", ports[1])),
        "{args}"
    );
    assert!(
        args.contains(&format!("--advertise ${{HOSTNAME}}.{service_name}")),
        "{args}"
    );
    let container_ports: Vec<u64> = container["ports"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["containerPort"].as_u64().unwrap())
        .collect();
    assert_eq!(container_ports, ports);

    // the logs and checkpoints come from the claims, and /dev/shm is large enough
    let volumes = pod["volumes"].as_array().unwrap();
    let mounts = container["volumeMounts"].as_array().unwrap();
    let volume_of = |path: &str| {
        let m = mounts
            .iter()
            .find(|m| m["mountPath"] == path)
            .unwrap_or_else(|| panic!("nothing mounted at {path}"));
        volumes
            .iter()
            .find(|v| v["name"] == m["name"])
            .unwrap_or_else(|| panic!("no volume {}", m["name"]))
    };
    for (path, mode) in [("/logs", "ReadOnlyMany"), ("/checkpoints", "ReadWriteMany")] {
        let claim = str_at(volume_of(path), &["persistentVolumeClaim", "claimName"]);
        let pvc = claims
            .iter()
            .find(|c| c["metadata"]["name"] == claim)
            .unwrap_or_else(|| panic!("no claim {claim}"));
        let modes = pvc["spec"]["accessModes"].as_array().unwrap();
        assert!(modes.iter().any(|m| m == mode), "{claim}: {modes:?}");
        assert!(args.contains(path), "{args} does not use {path}");
    }
    assert_eq!(volume_of("/dev/shm")["emptyDir"]["medium"], "Memory");

    // the kustomization lists every manifest
    let kustomization: Value = serde_yaml_ng::from_str(
        &std::fs::read_to_string(k8s_dir().join("kustomization.yaml")).unwrap(),
    )
    .unwrap();
    let mut listed: Vec<&str> = kustomization["resources"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_str().unwrap())
        .collect();
    listed.sort_unstable();
    assert_eq!(listed, ["job.yaml", "service.yaml", "volumes.yaml"]);

    if let Ok(out) = Command::new("kubectl")
        .args(["kustomize"])
        .arg(k8s_dir())
        .stdin(Stdio::null())
        .output()
    {
        assert!(
            out.status.success(),
            "kubectl kustomize: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let rendered = String::from_utf8_lossy(&out.stdout);
        assert!(rendered.contains("completionMode: Indexed"), "{rendered}");
    }
}

/// The pod's command line, with the pod's environment, a local log and a coordinator that
/// is not there: `occ train` accepts every flag and stops at the rendezvous.
#[test]
fn the_pods_command_line_is_one_occ_train_accepts() {
    occ_tests::require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let log = d.join("drive.mcap");
    let sim = Command::new(occ_tests::bin("occ"))
        .args(["sim", "--duration", "1", "--out"])
        .arg(&log)
        .output()
        .unwrap();
    assert!(sim.status.success());
    let docs = documents();
    let job = kind(&docs, "Job")[0];
    let args = job["spec"]["template"]["spec"]["containers"][0]["args"][0]
        .as_str()
        .unwrap();
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let train_toml = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/train.toml");
    let line = args
        .replace("${JOB_COMPLETION_INDEX}", "1")
        .replace("${HOSTNAME}.occ-train", "127.0.0.1")
        .replace("/opt/occ/deploy/train.toml", train_toml.to_str().unwrap())
        .replace("/logs/*.mcap", log.to_str().unwrap())
        .replace("/checkpoints", d.to_str().unwrap())
        .replace("occ-train-0.occ-train:29500", &format!("127.0.0.1:{port}"))
        .replace("--collective-timeout-s 600", "--collective-timeout-s 1");
    let words: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(&words[..3], ["exec", "occ", "train"], "{line}");
    let out = Command::new(occ_tests::bin("occ"))
        .args(&words[2..])
        .current_dir(d)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = occ_tests::strip_ansi(&String::from_utf8_lossy(&out.stderr));
    assert!(
        err.contains(&format!(
            "rank 1: the rendezvous at the coordinator 127.0.0.1:{port} did not complete in 1 s"
        )),
        "{line}\n{err}"
    );
}
