//! Test helpers for dual-camera model files: assembled from the committed fixtures exactly as
//! `tests/models/dual_parity.rs` assembles them (`seg.` = `fixtures/lraspp/weights.safetensors`,
//! `ffm60.` / `ffm120.` = `fixtures/fusion/weights_<type>.safetensors`), and the fixture pair
//! `fixtures/dual/cam120.png` (240×152) / `cam60.png` (200×126), taken on the authors' rig.

#![allow(dead_code)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::SafeTensors;
use safetensors::tensor::TensorView;
use semshare_service::model::fusion::FfmKind;

/// The fixture pair's sizes, `(width, height)`.
pub const PAIR120: (u32, u32) = (240, 152);
pub const PAIR60: (u32, u32) = (200, 126);

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// A tensor of an assembled file: name, dtype, shape, little-endian bytes.
pub type Tensor = (String, safetensors::Dtype, Vec<usize>, Vec<u8>);

/// Every tensor of each `(prefix, file, only)` part whose name starts with `only`, renamed
/// `prefix + rest`, passed through `edit`.
pub fn tensors(parts: &[(&str, PathBuf, &str)], edit: impl Fn(&mut Tensor)) -> Vec<Tensor> {
    let mut out = Vec::new();
    for (prefix, path, only) in parts {
        let bytes = std::fs::read(path).unwrap();
        let file = SafeTensors::deserialize(&bytes).unwrap();
        for (name, view) in file.tensors() {
            let Some(rest) = name.strip_prefix(only) else {
                continue;
            };
            let mut tensor = (
                format!("{prefix}{rest}"),
                view.dtype(),
                view.shape().to_vec(),
                view.data().to_vec(),
            );
            edit(&mut tensor);
            out.push(tensor);
        }
    }
    out
}

/// A safetensors file of `tensors` with `metadata`.
pub fn serialize(tensors: &[Tensor], metadata: &[(&str, &str)]) -> Vec<u8> {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(name, dtype, shape, data)| {
            (
                name.clone(),
                TensorView::new(*dtype, shape.clone(), data).unwrap(),
            )
        })
        .collect();
    let metadata: HashMap<String, String> = metadata
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    safetensors::serialize(views, Some(metadata)).unwrap()
}

/// The parts of a loosely coupled file with fusion modules of `kind`.
pub fn loosely_parts(kind: FfmKind) -> Vec<(&'static str, PathBuf, &'static str)> {
    let fusion = fixtures().join(format!("fusion/weights_{kind}.safetensors"));
    vec![
        ("seg.", fixtures().join("lraspp/weights.safetensors"), ""),
        ("ffm60.", fusion.clone(), "ffm60."),
        ("ffm120.", fusion, "ffm120."),
    ]
}

/// The metadata of a loosely coupled file with stage I sharing and fusion modules of `kind`.
pub fn loosely_metadata(kind: FfmKind) -> Vec<(&'static str, &'static str)> {
    vec![
        ("semshare.mode", "loosely"),
        ("semshare.flow", "none"),
        ("semshare.classes", "6"),
        ("semshare.ffm60", kind.name()),
        ("semshare.ffm120", kind.name()),
    ]
}

/// A loosely coupled file with fusion modules of `kind`.
pub fn loosely_bytes(kind: FfmKind) -> Vec<u8> {
    serialize(
        &tensors(&loosely_parts(kind), |_| ()),
        &loosely_metadata(kind),
    )
}

/// A baseline dual file whose segmentation network has only `classes` classes (its classifier
/// rows cut off), otherwise a valid file.
pub fn baseline_bytes_with_classes(classes: usize) -> Vec<u8> {
    let parts = [("seg.", fixtures().join("lraspp/weights.safetensors"), "")];
    let cut = |tensor: &mut Tensor| {
        let (name, _, shape, data) = tensor;
        if name.contains("_classifier.") {
            let row = data.len() / shape[0];
            shape[0] = classes;
            data.truncate(classes * row);
        }
    };
    let classes_text = classes.to_string();
    serialize(
        &tensors(&parts, cut),
        &[
            ("semshare.mode", "baseline"),
            ("semshare.classes", classes_text.as_str()),
        ],
    )
}

/// Writes `bytes` to a fresh file `name` in the temp folder, unique to this process.
pub fn write_temp(name: &str, bytes: &[u8]) -> PathBuf {
    let path = std::env::temp_dir().join(format!("semshare_{}_{name}", std::process::id()));
    std::fs::write(&path, bytes).unwrap();
    path
}
