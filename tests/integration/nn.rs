//! The model file from outside Rust: numpy + safetensors load it and reproduce the Rust outputs.
//!
//! Needs `python3` with the pip packages `safetensors` and `numpy` (set `FIREFLAKES_PYTHON` to pick an
//! interpreter, e.g. a venv). Without them the test prints a note and passes without checking.

use fireflakes::nn::{Exec, Head, Model, Normalizer, Soa};
use fireflakes::rng::{Counter, Stream};
use std::process::Command;

fn python() -> String {
    std::env::var("FIREFLAKES_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn has_modules(py: &str) -> bool {
    Command::new(py)
        .args(["-c", "import safetensors.numpy, numpy"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

const SCRIPT: &str = r#"
import json, sys
import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file
path, n = sys.argv[1], int(sys.argv[2])
t = load_file(path)
with safe_open(path, framework="numpy") as f:
    meta = {k: json.loads(v) for k, v in f.metadata().items()}
def mlp(prefix, dims, x):  # x: samples × features
    nl = len(dims) - 1
    for k in range(nl):
        w, b = t[f"{prefix}.{2*k}.weight"], t[f"{prefix}.{2*k}.bias"]
        x = x.astype(np.float64) @ w.T.astype(np.float64) + b
        if k < nl - 1:
            x = np.maximum(x, 0.0)
    return x
dims = lambda s: [int(v) for v in s.split("-")]
xg = np.fromfile(sys.argv[3], dtype="<f4").reshape(5, n).T
xm = np.fromfile(sys.argv[4], dtype="<f4").reshape(24, n).T
g = (xg - t["generator.norm.mean"]) / t["generator.norm.std"]
logits = mlp("generator", dims(meta["generator_arch"]), g)
e = np.exp(logits - logits.max(axis=1, keepdims=True))
p = e[:, 1] / e.sum(axis=1)
m = (xm - t["modifier.norm_in.mean"]) / t["modifier.norm_in.std"]
dv = mlp("modifier", dims(meta["modifier_arch"]), m) * t["modifier.norm_out.std"] + t["modifier.norm_out.mean"]
print(json.dumps({"p": p.tolist(), "dv": dv.T.reshape(-1).tolist(),
                  "features": meta["generator_features"], "version": meta["version"],
                  "scenes": meta["training_scenes"]}))
"#;

fn model() -> Model {
    let mut m = Model::untrained(42);
    let mut c = Counter::new(42, 1, 2, Stream::Training);
    for l in m.generator.layers.iter_mut().chain(&mut m.modifier.layers) {
        for b in &mut l.b {
            *b = c.normal() * 0.2;
        }
    }
    m.gen_norm = Normalizer {
        mean: vec![0.1, 0.2, -0.1, 1.0, 0.5],
        std: vec![0.4, 0.5, 0.6, 0.7, 0.3],
    };
    m.mod_in_norm = Normalizer {
        mean: (0..24).map(|k| 0.02 * k as f32).collect(),
        std: (0..24).map(|k| 0.6 + 0.03 * k as f32).collect(),
    };
    m.mod_out_norm = Normalizer {
        mean: vec![0.01, -0.02, 0.03],
        std: vec![0.2, 0.25, 0.3],
    };
    m.meta.training_scenes = vec!["attack".into(), "down".into()];
    m
}

fn write_f32(path: &std::path::Path, v: &[f32]) {
    let b: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(path, b).unwrap();
}

#[test]
fn numpy_and_safetensors_reproduce_the_rust_outputs() {
    let py = python();
    if !has_modules(&py) {
        crate::common::loud(&format!(
            "SKIPPED the Python interop check: `{py}` lacks the pip packages safetensors and numpy \
             (pip install safetensors numpy, or set FIREFLAKES_PYTHON)"
        ));
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let m = model();
    m.save(&path).unwrap();
    let n = 97;
    let mut c = Counter::new(3, 0, 0, Stream::Training);
    let xg: Vec<f32> = (0..5 * n).map(|_| c.normal()).collect();
    let xm: Vec<f32> = (0..24 * n).map(|_| c.normal()).collect();
    write_f32(&dir.path().join("xg.bin"), &xg);
    write_f32(&dir.path().join("xm.bin"), &xm);
    let loaded = Model::load(&path).unwrap();
    let mut sc = loaded.scratch();
    let mut p = vec![0.0; n];
    let mut dv = vec![0.0; 3 * n];
    let mut exec = Exec::caller(&mut sc);
    loaded.infer(
        Head::BirthProbability,
        n,
        &Soa::new(&xg, n),
        &mut p,
        &mut exec,
    );
    loaded.infer(Head::DeltaV, n, &Soa::new(&xm, n), &mut dv, &mut exec);
    let out = Command::new(&py)
        .args(["-c", SCRIPT])
        .arg(&path)
        .arg(n.to_string())
        .arg(dir.path().join("xg.bin"))
        .arg(dir.path().join("xm.bin"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["version"], 1);
    assert_eq!(v["scenes"], serde_json::json!(["attack", "down"]));
    assert_eq!(
        v["features"],
        serde_json::json!(["vx", "vy", "vz", "temperature", "density"])
    );
    // numpy computes in f64 with division by std; Rust in f32 with multiplication by 1/std:
    // |Δ| ≤ 1e-5·(1 + |y|)
    let pp: Vec<f64> = serde_json::from_value(v["p"].clone()).unwrap();
    let pd: Vec<f64> = serde_json::from_value(v["dv"].clone()).unwrap();
    assert_eq!(pp.len(), n);
    assert_eq!(pd.len(), 3 * n);
    for (a, b) in p.iter().zip(&pp) {
        assert!(
            (*a as f64 - b).abs() <= 1e-5 * (1.0 + b.abs()),
            "p {a} vs {b}"
        );
    }
    for (a, b) in dv.iter().zip(&pd) {
        assert!(
            (*a as f64 - b).abs() <= 1e-5 * (1.0 + b.abs()),
            "dv {a} vs {b}"
        );
    }
    assert!(
        pp.iter().any(|&q| q > 0.05 && q < 0.95),
        "degenerate test probabilities"
    );
}

#[test]
fn load_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.safetensors");
    let e = Model::load(&missing).unwrap_err().to_string();
    assert!(e.contains("nope.safetensors"), "{e}");
    let path = dir.path().join("cut.safetensors");
    model().save(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() - 7]).unwrap();
    let e = Model::load(&path).unwrap_err().to_string();
    assert!(
        e.starts_with(&format!("{}: invalid:", path.display())),
        "{e}"
    );
    // a save over an existing file is atomic: no temporary file is left behind
    model().save(&path).unwrap();
    assert_eq!(Model::load(&path).unwrap(), model());
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(names, vec!["cut.safetensors".to_string()]);
}
