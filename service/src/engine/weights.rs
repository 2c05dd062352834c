//! Loading PyTorch state dicts saved as safetensors.
//!
//! A [`WeightFile`] owns the file's bytes; a [`Weights`] is a cursor into it at a key prefix,
//! descended with [`Weights::pp`] exactly as the PyTorch module tree is
//! (`weights.pp("backbone").pp(3)` reads `backbone.3.*`). Every tensor read is recorded, so that
//! [`WeightFile::check_all_used`] can reject a file carrying tensors the model did not expect:
//! nothing is ever skipped silently in either direction.
//!
//! `f32`, `f16`, `bf16` (and `f64`) tensors are accepted and converted to `f32` at load.

use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};

/// Why weights could not be loaded. Every variant names the file or the full tensor key.
#[derive(Debug, thiserror::Error)]
pub enum WeightLoadError {
    /// The file could not be read.
    #[error("cannot read weights file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file is not a valid safetensors file (truncated, bad header, bad offsets).
    #[error("{path} is not a valid safetensors file: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What the safetensors parser reported.
        reason: String,
    },
    /// The model needs a tensor the file does not have.
    #[error("{path}: missing tensor `{key}` (expected shape {expected:?})")]
    Missing {
        /// The file.
        path: PathBuf,
        /// The full key.
        key: String,
        /// The shape the model expects.
        expected: Vec<usize>,
    },
    /// A tensor has the wrong shape.
    #[error("{path}: tensor `{key}` has shape {found:?}, expected {expected:?}")]
    Shape {
        /// The file.
        path: PathBuf,
        /// The full key.
        key: String,
        /// The shape the model expects.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// A tensor's element type cannot be converted to `f32`.
    #[error("{path}: tensor `{key}` has dtype {dtype}, expected one of F32, F16, BF16, F64")]
    Dtype {
        /// The file.
        path: PathBuf,
        /// The full key.
        key: String,
        /// The dtype in the file.
        dtype: String,
    },
    /// A tensor holds NaN or infinity.
    #[error("{path}: tensor `{key}` holds a non-finite value at flat index {index}")]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// The full key.
        key: String,
        /// Index of the first offending element.
        index: usize,
    },
    /// The file holds tensors the model does not use.
    #[error("{path}: {count} unexpected tensor(s), first `{first}` (shape {shape:?})", count = keys.len(), first = keys[0].0, shape = keys[0].1)]
    Unexpected {
        /// The file.
        path: PathBuf,
        /// Every unused key with its shape, sorted.
        keys: Vec<(String, Vec<usize>)>,
    },
    /// The file's metadata does not describe the expected model.
    #[error("{path}: metadata `{key}`: {reason}")]
    Metadata {
        /// The file.
        path: PathBuf,
        /// The metadata key.
        key: String,
        /// What is wrong.
        reason: String,
    },
}

/// A safetensors file held in memory, with the record of which tensors were read.
#[derive(Debug)]
pub struct WeightFile {
    path: PathBuf,
    bytes: Vec<u8>,
    used: RefCell<BTreeSet<String>>,
}

/// Keys a PyTorch state dict carries that no inference model reads.
fn is_bookkeeping(key: &str) -> bool {
    key.ends_with(".num_batches_tracked")
}

impl WeightFile {
    /// Reads and validates a safetensors file.
    pub fn open(path: impl AsRef<Path>) -> Result<WeightFile, WeightLoadError> {
        let path = path.as_ref().to_path_buf();
        let bytes = std::fs::read(&path).map_err(|source| WeightLoadError::Io {
            path: path.clone(),
            source,
        })?;
        WeightFile::from_bytes(path, bytes)
    }

    /// Validates safetensors bytes; `path` is only used in messages.
    pub fn from_bytes(
        path: impl Into<PathBuf>,
        bytes: Vec<u8>,
    ) -> Result<WeightFile, WeightLoadError> {
        let path = path.into();
        SafeTensors::deserialize(&bytes).map_err(|err| WeightLoadError::Format {
            path: path.clone(),
            reason: err.to_string(),
        })?;
        Ok(WeightFile {
            path,
            bytes,
            used: RefCell::new(BTreeSet::new()),
        })
    }

    /// The file this was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The raw bytes of the file (e.g. to hash them into a model id).
    pub fn bytes(&self) -> &[u8] {
        &self.bytes
    }

    fn tensors(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("validated in WeightFile::from_bytes")
    }

    /// The file's `__metadata__` map (empty when absent).
    pub fn metadata(&self) -> BTreeMap<String, String> {
        SafeTensors::read_metadata(&self.bytes)
            .ok()
            .and_then(|(_, meta)| meta.metadata().clone())
            .map(|m| m.into_iter().collect())
            .unwrap_or_default()
    }

    /// Every tensor key in the file with its shape, sorted.
    pub fn keys(&self) -> Vec<(String, Vec<usize>)> {
        let mut keys: Vec<_> = self
            .tensors()
            .iter()
            .map(|(name, view)| (name.to_string(), view.shape().to_vec()))
            .collect();
        keys.sort();
        keys
    }

    /// A cursor at the root of the key tree.
    pub fn root(&self) -> Weights<'_> {
        Weights {
            file: self,
            prefix: String::new(),
        }
    }

    /// Fails if the file holds tensors that were never read (other than PyTorch bookkeeping
    /// such as `num_batches_tracked`).
    pub fn check_all_used(&self) -> Result<(), WeightLoadError> {
        let used = self.used.borrow();
        let unexpected: Vec<_> = self
            .keys()
            .into_iter()
            .filter(|(key, _)| !used.contains(key) && !is_bookkeeping(key))
            .collect();
        if unexpected.is_empty() {
            Ok(())
        } else {
            Err(WeightLoadError::Unexpected {
                path: self.path.clone(),
                keys: unexpected,
            })
        }
    }

    fn read(&self, key: &str, expected: &[usize]) -> Result<Vec<f32>, WeightLoadError> {
        let tensors = self.tensors();
        let view = tensors.tensor(key).map_err(|_| WeightLoadError::Missing {
            path: self.path.clone(),
            key: key.to_string(),
            expected: expected.to_vec(),
        })?;
        if view.shape() != expected {
            return Err(WeightLoadError::Shape {
                path: self.path.clone(),
                key: key.to_string(),
                expected: expected.to_vec(),
                found: view.shape().to_vec(),
            });
        }
        let bytes = view.data();
        let values: Vec<f32> = match view.dtype() {
            Dtype::F32 => bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            Dtype::F16 => bytes
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            Dtype::BF16 => bytes
                .chunks_exact(2)
                .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            Dtype::F64 => bytes
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().expect("chunks of 8")) as f32)
                .collect(),
            other => {
                return Err(WeightLoadError::Dtype {
                    path: self.path.clone(),
                    key: key.to_string(),
                    dtype: format!("{other:?}"),
                });
            }
        };
        if let Some(index) = values.iter().position(|v| !v.is_finite()) {
            return Err(WeightLoadError::NonFinite {
                path: self.path.clone(),
                key: key.to_string(),
                index,
            });
        }
        self.used.borrow_mut().insert(key.to_string());
        Ok(values)
    }

    fn contains(&self, key: &str) -> bool {
        self.tensors().tensor(key).is_ok()
    }
}

/// A cursor into a [`WeightFile`] at a key prefix, mirroring a PyTorch module path.
#[derive(Clone, Debug)]
pub struct Weights<'a> {
    file: &'a WeightFile,
    prefix: String,
}

impl<'a> Weights<'a> {
    /// Descends into a submodule: `pp("block").pp(0)` is `<prefix>.block.0`.
    pub fn pp(&self, name: impl std::fmt::Display) -> Weights<'a> {
        let prefix = if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        };
        Weights {
            file: self.file,
            prefix,
        }
    }

    /// The full key of `name` under this prefix.
    pub fn key(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// Reads tensor `name` as `f32`, checking that its shape is exactly `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, WeightLoadError> {
        self.file.read(&self.key(name), shape)
    }

    /// Whether tensor `name` exists under this prefix.
    pub fn contains(&self, name: &str) -> bool {
        self.file.contains(&self.key(name))
    }

    /// The shape of tensor `name` under this prefix, if it exists (reading it still checks the
    /// shape and marks it used).
    pub fn shape(&self, name: &str) -> Option<Vec<usize>> {
        let tensors = self.file.tensors();
        tensors
            .tensor(&self.key(name))
            .ok()
            .map(|view| view.shape().to_vec())
    }

    /// The file these weights come from.
    pub fn file(&self) -> &'a WeightFile {
        self.file
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::tensor::TensorView;

    fn file_with(tensors: &[(&str, Dtype, Vec<usize>, Vec<u8>)]) -> WeightFile {
        let views: Vec<(String, TensorView<'_>)> = tensors
            .iter()
            .map(|(name, dtype, shape, data)| {
                (
                    name.to_string(),
                    TensorView::new(*dtype, shape.clone(), data).unwrap(),
                )
            })
            .collect();
        let bytes = safetensors::serialize(views, None).unwrap();
        WeightFile::from_bytes("test.safetensors", bytes).unwrap()
    }

    fn f32_bytes(values: &[f32]) -> Vec<u8> {
        values.iter().flat_map(|v| v.to_le_bytes()).collect()
    }

    #[test]
    fn reads_f32_f16_bf16_and_tracks_use() {
        let f16: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
            .collect();
        let bf16: Vec<u8> = [0.25f32, 4.0]
            .iter()
            .flat_map(|v| half::bf16::from_f32(*v).to_le_bytes())
            .collect();
        let file = file_with(&[
            ("a.weight", Dtype::F32, vec![2], f32_bytes(&[1.0, 2.0])),
            ("a.b.weight", Dtype::F16, vec![2, 1], f16),
            ("c", Dtype::BF16, vec![2], bf16),
            (
                "bn.num_batches_tracked",
                Dtype::I64,
                vec![],
                7i64.to_le_bytes().to_vec(),
            ),
        ]);
        let root = file.root();
        assert_eq!(root.pp("a").get("weight", &[2]).unwrap(), vec![1.0, 2.0]);
        assert_eq!(
            root.pp("a").pp("b").get("weight", &[2, 1]).unwrap(),
            vec![1.5, -2.0]
        );
        let err = file.check_all_used().unwrap_err().to_string();
        assert!(err.contains("`c`"), "{err}");
        assert_eq!(root.get("c", &[2]).unwrap(), vec![0.25, 4.0]);
        file.check_all_used().unwrap();
    }

    #[test]
    fn errors_name_the_key_and_both_shapes() {
        let file = file_with(&[("x.weight", Dtype::F32, vec![2], f32_bytes(&[1.0, 2.0]))]);
        let err = file
            .root()
            .pp("x")
            .get("weight", &[3])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("x.weight") && err.contains("[2]") && err.contains("[3]"),
            "{err}"
        );
        let err = file
            .root()
            .pp("y")
            .get("bias", &[3])
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing tensor `y.bias`"), "{err}");
    }

    #[test]
    fn rejects_integer_and_non_finite_tensors() {
        let file = file_with(&[
            ("i", Dtype::I32, vec![1], 5i32.to_le_bytes().to_vec()),
            ("n", Dtype::F32, vec![2], f32_bytes(&[1.0, f32::NAN])),
        ]);
        assert!(matches!(
            file.root().get("i", &[1]),
            Err(WeightLoadError::Dtype { .. })
        ));
        assert!(matches!(
            file.root().get("n", &[2]),
            Err(WeightLoadError::NonFinite { index: 1, .. })
        ));
    }

    #[test]
    fn truncated_file_is_a_format_error_naming_the_file() {
        let file = file_with(&[("x", Dtype::F32, vec![2], f32_bytes(&[1.0, 2.0]))]);
        let mut bytes = file.bytes().to_vec();
        bytes.truncate(bytes.len() - 3);
        let err = WeightFile::from_bytes("cut.safetensors", bytes).unwrap_err();
        assert!(matches!(err, WeightLoadError::Format { .. }));
        assert!(err.to_string().contains("cut.safetensors"));
    }
}
