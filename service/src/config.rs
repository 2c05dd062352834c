//! The daemon's configuration: the shipped defaults of `models/default.toml`, a user's TOML file
//! laid over them key by key, then the command line. Every error names the key it is about.

use std::path::{Path, PathBuf};
use std::time::Duration;

use semshare_proto::{CameraId, InferenceMode, RigLimits, RigName};

/// The shipped defaults, embedded so the binary works from any folder.
pub const DEFAULT_CONFIG_TOML: &str = include_str!("../../models/default.toml");

/// The weights used when neither the config nor the command line names a file: the random-weight
/// fixture of this source tree, until a trained model ships.
pub const DEFAULT_WEIGHTS: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/lraspp/weights.safetensors"
);

/// The most engine threads one branch may ask for.
const MAX_THREADS: i64 = 256;

/// Everything `semshared serve` runs with, checked.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServeConfig {
    /// The rig name, root of every service name.
    pub rig: RigName,
    /// Image width and height per camera, in [`CameraId`] order.
    pub cameras: [(u32, u32); 2],
    /// The segmentation weights (safetensors).
    pub weights: PathBuf,
    /// The inference mode; only [`InferenceMode::Baseline`] exists so far.
    pub mode: InferenceMode,
    /// iceoryx2's `global.prefix` for every shared-memory file.
    pub prefix: String,
    /// After this long without a frame pair, the heartbeat reports `sensor_silent`.
    pub sensor_timeout: Duration,
    /// Engine threads of each branch's pool, in [`CameraId`] order.
    pub threads: [usize; 2],
}

/// Overrides from the command line, applied after the files.
#[derive(Clone, Debug, Default)]
pub struct ConfigOverrides {
    /// `--weights`.
    pub weights: Option<PathBuf>,
    /// `--prefix`.
    pub prefix: Option<String>,
    /// `--rig`.
    pub rig: Option<String>,
}

/// Loading or checking the configuration failed.
#[derive(Debug, thiserror::Error)]
pub enum ConfigLoadError {
    /// The config file cannot be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not valid TOML.
    #[error("config {origin} is not valid TOML: {message}")]
    Parse {
        /// The file, or "built-in defaults".
        origin: String,
        /// The parser's message (with line and column).
        message: String,
    },
    /// A key that the daemon does not know.
    #[error("config key `{key}` is unknown (known keys here: {known})")]
    UnknownKey {
        /// The full dotted key.
        key: String,
        /// The keys allowed in that table.
        known: String,
    },
    /// A required key is missing.
    #[error("config key `{key}` is missing")]
    Missing {
        /// The full dotted key.
        key: String,
    },
    /// A key has a value of the wrong type.
    #[error("config key `{key}` must be {expected}")]
    WrongType {
        /// The full dotted key.
        key: String,
        /// What it must be.
        expected: &'static str,
    },
    /// A key has a value of the right type that is not allowed.
    #[error("config key `{key}`: {reason}")]
    Invalid {
        /// The full dotted key.
        key: String,
        /// Why.
        reason: String,
    },
    /// A feature that the config asks for is not implemented yet.
    #[error("config key `{key}`: {what} is not supported yet")]
    NotSupportedYet {
        /// The full dotted key.
        key: String,
        /// What was asked for.
        what: String,
    },
}

impl ServeConfig {
    /// The shipped defaults, with `file` (if any) laid over them, then `overrides`.
    pub fn load(
        file: Option<&Path>,
        overrides: &ConfigOverrides,
    ) -> Result<ServeConfig, ConfigLoadError> {
        let mut table = parse(DEFAULT_CONFIG_TOML, "built-in defaults")?;
        let mut base_dir = None;
        if let Some(path) = file {
            let text = std::fs::read_to_string(path).map_err(|source| ConfigLoadError::Read {
                path: path.to_owned(),
                source,
            })?;
            let user = parse(&text, &path.display().to_string())?;
            merge(&mut table, user);
            base_dir = path.parent().map(Path::to_owned);
        }
        let mut config = from_table(&table, base_dir.as_deref())?;
        if let Some(weights) = &overrides.weights {
            config.weights = weights.clone();
        }
        if let Some(prefix) = &overrides.prefix {
            config.prefix = check_prefix("--prefix", prefix)?;
        }
        if let Some(rig) = &overrides.rig {
            config.rig = RigName::new(rig).map_err(|err| ConfigLoadError::Invalid {
                key: "--rig".into(),
                reason: err.to_string(),
            })?;
        }
        Ok(config)
    }

    /// Parses `text` laid over the shipped defaults; relative paths resolve against `base_dir`.
    pub fn from_toml_str(
        text: &str,
        base_dir: Option<&Path>,
    ) -> Result<ServeConfig, ConfigLoadError> {
        let mut table = parse(DEFAULT_CONFIG_TOML, "built-in defaults")?;
        merge(&mut table, parse(text, "string")?);
        from_table(&table, base_dir)
    }

    /// `(width, height)` of `camera`'s images.
    pub fn camera_size(&self, camera: CameraId) -> (u32, u32) {
        self.cameras[camera.index()]
    }

    /// The limits every frame pair header is validated against: the rig's image sizes, every
    /// pixel format (the engine reads RGB8, BGR8 and NV12 in place), any calibration id and skew.
    pub fn rig_limits(&self) -> RigLimits {
        RigLimits::new(
            self.camera_size(CameraId::Cam120),
            self.camera_size(CameraId::Cam60),
        )
    }
}

fn parse(text: &str, origin: &str) -> Result<toml::Table, ConfigLoadError> {
    text.parse::<toml::Table>()
        .map_err(|err| ConfigLoadError::Parse {
            origin: origin.to_owned(),
            message: err.to_string().trim_end().to_owned(),
        })
}

/// Lays `over` onto `base`: tables merge key by key, any other value replaces.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(base_table)), toml::Value::Table(over_table)) => {
                merge(base_table, over_table);
            }
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

/// A table being read, with its dotted path for error messages.
struct Section<'a> {
    path: String,
    table: &'a toml::Table,
}

impl<'a> Section<'a> {
    fn key(&self, name: &str) -> String {
        if self.path.is_empty() {
            name.to_owned()
        } else {
            format!("{}.{name}", self.path)
        }
    }

    fn allow_only(&self, known: &[&str]) -> Result<(), ConfigLoadError> {
        match self.table.keys().find(|key| !known.contains(&key.as_str())) {
            Some(key) => Err(ConfigLoadError::UnknownKey {
                key: self.key(key),
                known: known.join(", "),
            }),
            None => Ok(()),
        }
    }

    fn table(&self, name: &str) -> Result<Option<Section<'a>>, ConfigLoadError> {
        match self.table.get(name) {
            None => Ok(None),
            Some(toml::Value::Table(table)) => Ok(Some(Section {
                path: self.key(name),
                table,
            })),
            Some(_) => Err(ConfigLoadError::WrongType {
                key: self.key(name),
                expected: "a table",
            }),
        }
    }

    fn required_table(&self, name: &str) -> Result<Section<'a>, ConfigLoadError> {
        self.table(name)?.ok_or_else(|| ConfigLoadError::Missing {
            key: self.key(name),
        })
    }

    fn string(&self, name: &str) -> Result<Option<&'a str>, ConfigLoadError> {
        match self.table.get(name) {
            None => Ok(None),
            Some(toml::Value::String(value)) => Ok(Some(value)),
            Some(_) => Err(ConfigLoadError::WrongType {
                key: self.key(name),
                expected: "a string",
            }),
        }
    }

    fn required_string(&self, name: &str) -> Result<&'a str, ConfigLoadError> {
        self.string(name)?.ok_or_else(|| ConfigLoadError::Missing {
            key: self.key(name),
        })
    }

    /// An integer in `min..=max`.
    fn required_integer(&self, name: &str, min: i64, max: i64) -> Result<i64, ConfigLoadError> {
        match self.table.get(name) {
            None => Err(ConfigLoadError::Missing {
                key: self.key(name),
            }),
            Some(toml::Value::Integer(value)) if (min..=max).contains(value) => Ok(*value),
            Some(toml::Value::Integer(value)) => Err(ConfigLoadError::Invalid {
                key: self.key(name),
                reason: format!("{value} is outside {min}..={max}"),
            }),
            Some(_) => Err(ConfigLoadError::WrongType {
                key: self.key(name),
                expected: "an integer",
            }),
        }
    }

    fn size(&self) -> Result<(u32, u32), ConfigLoadError> {
        self.allow_only(&["width", "height"])?;
        let max = i64::from(semshare_proto::MAX_IMAGE_DIMENSION);
        Ok((
            self.required_integer("width", 1, max)? as u32,
            self.required_integer("height", 1, max)? as u32,
        ))
    }
}

fn check_prefix(key: &str, prefix: &str) -> Result<String, ConfigLoadError> {
    let valid = !prefix.is_empty()
        && prefix.len() <= 64
        && prefix
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.');
    if valid {
        Ok(prefix.to_owned())
    } else {
        Err(ConfigLoadError::Invalid {
            key: key.to_owned(),
            reason: format!(
                "{prefix:?} must be 1 to 64 ASCII letters, digits, '_', '-' or '.' (a file-name prefix)"
            ),
        })
    }
}

fn from_table(
    table: &toml::Table,
    base_dir: Option<&Path>,
) -> Result<ServeConfig, ConfigLoadError> {
    let root = Section {
        path: String::new(),
        table,
    };
    root.allow_only(&["rig", "model", "inference", "ipc", "threads"])?;

    let rig = root.required_table("rig")?;
    rig.allow_only(&["name", "cam120", "cam60", "calibration"])?;
    let name = rig.required_string("name")?;
    let rig_name = RigName::new(name).map_err(|err| ConfigLoadError::Invalid {
        key: rig.key("name"),
        reason: err.to_string(),
    })?;
    let cameras = [
        rig.required_table("cam120")?.size()?,
        rig.required_table("cam60")?.size()?,
    ];
    if let Some(calibration) = rig.table("calibration")?
        && let Some(key) = calibration.table.keys().next()
    {
        return Err(ConfigLoadError::NotSupportedYet {
            key: calibration.key(key),
            what: "a rig calibration (used by the sharing module)".into(),
        });
    }

    let model = root.required_table("model")?;
    model.allow_only(&["weights"])?;
    let weights = match model.string("weights")? {
        Some(path) => {
            let path = PathBuf::from(path);
            match base_dir {
                Some(dir) if path.is_relative() => dir.join(path),
                _ => path,
            }
        }
        None => PathBuf::from(DEFAULT_WEIGHTS),
    };

    let inference = root.required_table("inference")?;
    inference.allow_only(&["mode", "cam120", "cam60"])?;
    let mode = match inference.required_string("mode")? {
        "baseline" => InferenceMode::Baseline,
        other @ ("loosely" | "tightly") => {
            return Err(ConfigLoadError::NotSupportedYet {
                key: inference.key("mode"),
                what: format!("mode {other:?}"),
            });
        }
        other => {
            return Err(ConfigLoadError::Invalid {
                key: inference.key("mode"),
                reason: format!("{other:?} is not one of \"baseline\", \"loosely\", \"tightly\""),
            });
        }
    };
    for camera in CameraId::ALL {
        if let Some(section) = inference.table(camera.name())? {
            let size = section.size()?;
            let camera_size = cameras[camera.index()];
            if size != camera_size {
                return Err(ConfigLoadError::NotSupportedYet {
                    key: section.path.clone(),
                    what: format!(
                        "an inference resolution of {}×{} different from the camera's {}×{}",
                        size.0, size.1, camera_size.0, camera_size.1
                    ),
                });
            }
        }
    }

    let ipc = root.required_table("ipc")?;
    ipc.allow_only(&["prefix", "sensor_timeout_ms"])?;
    let prefix = check_prefix(&ipc.key("prefix"), ipc.required_string("prefix")?)?;
    let sensor_timeout_ms = ipc.required_integer("sensor_timeout_ms", 1, 3_600_000)?;

    let threads = root.required_table("threads")?;
    threads.allow_only(&["cam120", "cam60"])?;
    let threads = [
        threads.required_integer("cam120", 1, MAX_THREADS)? as usize,
        threads.required_integer("cam60", 1, MAX_THREADS)? as usize,
    ];

    Ok(ServeConfig {
        rig: rig_name,
        cameras,
        weights,
        mode,
        prefix,
        sensor_timeout: Duration::from_millis(sensor_timeout_ms as u64),
        threads,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn error(text: &str) -> String {
        ServeConfig::from_toml_str(text, None)
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn the_shipped_defaults_load() {
        let config = ServeConfig::from_toml_str("", None).unwrap();
        assert_eq!(config.rig.as_str(), "default");
        assert_eq!(config.cameras, [(960, 604), (960, 604)]);
        assert_eq!(config.threads, [1, 1]);
        assert_eq!(config.weights, PathBuf::from(DEFAULT_WEIGHTS));
        assert_eq!(config.mode, InferenceMode::Baseline);
    }

    #[test]
    fn a_user_file_overrides_key_by_key() {
        let config = ServeConfig::from_toml_str(
            "[rig.cam60]\nwidth = 64\nheight = 48\n[model]\nweights = \"w.safetensors\"\n",
            Some(Path::new("/etc/semshare")),
        )
        .unwrap();
        assert_eq!(config.cameras, [(960, 604), (64, 48)]);
        assert_eq!(config.weights, PathBuf::from("/etc/semshare/w.safetensors"));
    }

    #[test]
    fn every_error_names_its_key() {
        assert!(error("[rig]\ncolour = 1").contains("`rig.colour` is unknown"));
        assert!(error("bogus = 1").contains("`bogus` is unknown"));
        assert!(
            error("[rig.cam120]\nwidth = \"wide\"")
                .contains("`rig.cam120.width` must be an integer")
        );
        assert!(error("[rig.cam60]\nheight = 0").contains("`rig.cam60.height`"));
        assert!(error("[threads]\ncam60 = 0").contains("`threads.cam60`"));
        assert!(error("[rig]\nname = \"a/b\"").contains("`rig.name`"));
        assert!(error("[ipc]\nprefix = \"a/b\"").contains("`ipc.prefix`"));
        assert!(error("[inference]\nmode = \"fast\"").contains("`inference.mode`"));
        assert!(error("[inference]\nmode = \"tightly\"").contains("not supported yet"));
        assert!(error("[rig.calibration]\nk = 1").contains("`rig.calibration.k`"));
    }

    #[test]
    fn an_inference_resolution_other_than_the_cameras_is_not_supported_yet() {
        let message = error("[inference.cam120]\nwidth = 480\nheight = 302");
        assert!(message.contains("`inference.cam120`"), "{message}");
        assert!(message.contains("not supported yet"), "{message}");
        assert!(
            ServeConfig::from_toml_str("[inference.cam60]\nwidth = 960\nheight = 604", None)
                .is_ok()
        );
    }
}
