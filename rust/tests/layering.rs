//! The crate's layers, checked on the module sources: a module may use only
//! the layers below its own (error < geometry < physics < solve < lut <
//! wire < bindings), the generic solver no module of the crate but the error type,
//! and only `bindings` may mention pyo3 or numpy.

use std::fs;
use std::path::Path;

/// The layers, bottom first: a `crate::<name>` path names the layer.
const LAYERS: [&str; 7] = ["error", "geometry", "physics", "solve", "lut", "wire", "bindings"];

fn rank(module: &str) -> Option<usize> {
    LAYERS.iter().position(|l| *l == module)
}

/// The layer of a source file (path relative to `src`, `/`-separated): its
/// first component, without `.rs`. `None` for the crate root.
fn layer_of(rel: &str) -> Option<&str> {
    if rel == "lib.rs" {
        return None;
    }
    let first = rel.split('/').next().unwrap_or(rel);
    Some(first.strip_suffix(".rs").unwrap_or(first))
}

/// The first path segment after every `crate::` in `src`, including each
/// name of a `crate::{a, b::c}` group.
fn crate_refs(src: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = src;
    while let Some(i) = rest.find("crate::") {
        let before = rest[..i].chars().next_back();
        rest = &rest[i + "crate::".len()..];
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == '$') {
            continue; // `magrs_crate::`, `$crate::`: not this crate's path
        }
        if let Some(group) = rest.strip_prefix('{') {
            let end = group.find('}').unwrap_or(group.len());
            for item in group[..end].split(',') {
                let name: String = item
                    .trim()
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect();
                if !name.is_empty() {
                    out.push(name);
                }
            }
        } else {
            out.push(rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect());
        }
    }
    out
}

/// Every violation of the rules in one file.
fn violations(rel: &str, src: &str) -> Vec<String> {
    let mut v = Vec::new();
    let Some(layer) = layer_of(rel) else {
        return v;
    };
    let Some(own) = rank(layer) else {
        return vec![format!("src/{rel}: in no layer (known: {LAYERS:?})")];
    };
    for name in crate_refs(src) {
        match rank(&name) {
            None => v.push(format!("src/{rel}: crate::{name} is no layer of the crate")),
            Some(r) if r > own => v.push(format!("src/{rel} ({layer}) uses the higher layer crate::{name}")),
            Some(r) if rel == "solve/solver.rs" && r > 0 => {
                v.push(format!("src/{rel}: the generic solver uses crate::{name}"))
            }
            _ => {}
        }
    }
    if src.contains("super::super") {
        v.push(format!("src/{rel}: super::super (name the layer as crate::<layer>)"));
    }
    if layer != "bindings" {
        for word in ["pyo3", "numpy"] {
            if src.contains(word) {
                v.push(format!("src/{rel}: mentions {word} outside bindings"));
            }
        }
    }
    v
}

fn sources(dir: &Path, root: &Path, out: &mut Vec<(String, String)>) {
    for entry in fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            sources(&path, root, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            let rel = path.strip_prefix(root).unwrap().to_string_lossy().replace('\\', "/");
            out.push((rel, fs::read_to_string(&path).unwrap()));
        }
    }
}

#[test]
fn modules_use_only_lower_layers() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    sources(&root, &root, &mut files);
    files.sort();
    for layer in &LAYERS[1..] {
        assert!(
            files.iter().any(|(rel, _)| layer_of(rel) == Some(*layer)),
            "no source of layer {layer}"
        );
    }
    let bad: Vec<String> = files.iter().flat_map(|(rel, src)| violations(rel, src)).collect();
    assert!(bad.is_empty(), "layering violations:\n{}", bad.join("\n"));
}

#[test]
fn the_checker_catches_upward_and_python_uses() {
    // physics importing the pose state from the solver (the old effects.rs)
    let old = "use crate::error::{Error, Result};\nuse crate::solve::localize::{tangent_basis, PoseState};\n";
    assert_eq!(violations("physics/model.rs", old).len(), 1);
    assert_eq!(violations("physics/model.rs", "use crate::{geometry, lut};").len(), 1);
    // the old flat layout: effects.rs is in no layer, crate::localize no layer
    assert_eq!(violations("effects.rs", old).len(), 1);
    assert_eq!(
        violations("physics/fields.rs", "crate::localize::tangent_basis(u)").len(),
        1
    );
    assert_eq!(
        violations("solve/solver.rs", "use crate::physics::fields::Source;").len(),
        1
    );
    assert_eq!(violations("geometry.rs", "use pyo3::prelude::*;").len(), 1);
    assert!(violations("bindings/lut.rs", "use pyo3::prelude::*;\nuse crate::lut::LookupTable;").is_empty());
    assert!(violations("lut.rs", "use crate::geometry::slerp; $crate::x").is_empty());
}
