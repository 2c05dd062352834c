//! The daemon's configuration: the shipped defaults of `models/default.toml`, a user's TOML file
//! laid over them key by key, then the command line. Every error names the key it is about.

use std::path::{Path, PathBuf};
use std::time::Duration;

use semshare_proto::{CameraId, InferenceMode, RigLimits, RigName, WaitStrategy};

use crate::engine::weights::{WeightFile, WeightLoadError};
use crate::handoff::PAIRS_IN_FLIGHT;
use crate::model::rig::{Intrinsics, RigGeometry};

/// The shipped defaults, embedded so the binary works from any folder.
pub const DEFAULT_CONFIG_TOML: &str = include_str!("../../models/default.toml");

/// The weights used when neither the config nor the command line names a file: the shipped
/// trained model `models/loosely_bottleneck_ft.safetensors` (its README says how it was made and
/// what it scores), compiled into the binary so that an installed `semshared` serves from any
/// folder.
pub const BUILT_IN_WEIGHTS: &[u8] =
    include_bytes!("../../models/loosely_bottleneck_ft.safetensors");

/// How the built-in weights are named in logs and messages.
pub const BUILT_IN_WEIGHTS_NAME: &str = "built-in models/loosely_bottleneck_ft.safetensors";

/// Where the daemon's weights come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum WeightsSource {
    /// [`BUILT_IN_WEIGHTS`]: neither `model.weights` nor `--weights` was given.
    BuiltIn,
    /// A safetensors file.
    File(PathBuf),
}

impl WeightsSource {
    /// Reads and validates the weights.
    pub fn open(&self) -> Result<WeightFile, WeightLoadError> {
        match self {
            WeightsSource::BuiltIn => {
                WeightFile::from_bytes(BUILT_IN_WEIGHTS_NAME, BUILT_IN_WEIGHTS.to_vec())
            }
            WeightsSource::File(path) => WeightFile::open(path),
        }
    }
}

impl std::fmt::Display for WeightsSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WeightsSource::BuiltIn => f.write_str(BUILT_IN_WEIGHTS_NAME),
            WeightsSource::File(path) => write!(f, "{}", path.display()),
        }
    }
}

/// The most engine threads one pool may ask for.
const MAX_THREADS: i64 = 256;

/// Everything `semshared serve` runs with, checked.
#[derive(Clone, Debug, PartialEq)]
pub struct ServeConfig {
    /// The rig name, root of every service name.
    pub rig: RigName,
    /// Image width and height per camera, in [`CameraId`] order.
    pub cameras: [(u32, u32); 2],
    /// The cameras' intrinsics and relative rotation (checked: finite, invertible, overlapping).
    pub geometry: RigGeometry,
    /// The weights (safetensors): a plain segmentation network (served as the per-branch
    /// baseline) or a dual-camera model, whose metadata names its mode.
    pub weights: WeightsSource,
    /// `inference.mode`: the mode the weights file must have, when the config states one (the
    /// mode itself always comes from the file).
    pub mode: Option<InferenceMode>,
    /// iceoryx2's `global.prefix` for every shared-memory file.
    pub prefix: String,
    /// After this long without a frame pair, the heartbeat reports `sensor_silent`.
    pub sensor_timeout: Duration,
    /// How the IPC thread waits for the next frame pair while no pair is in flight (`ipc.wait`,
    /// `--wait`): `block` sleeps in the WaitSet, the others spin for bounded times
    /// ([`semshare_proto::wait`]).
    pub ipc_wait: WaitStrategy,
    /// How the stages of a pair share the cores (`threads.schedule`).
    pub schedule: Schedule,
    /// Engine threads of the one pool every stage runs on with [`Schedule::Shared`]
    /// (`threads.engine`; `"all"` resolves to the CPUs this process may run on).
    pub engine_threads: usize,
    /// Engine threads of each branch's own pool with [`Schedule::PerBranch`] and
    /// [`Schedule::Serial`] (`threads.cam120`, `threads.cam60`), in [`CameraId`] order.
    pub threads: [usize; 2],
    /// Engine threads of the join stage's own pool with [`Schedule::PerBranch`] and
    /// [`Schedule::Serial`] (`threads.join`; used by dual-camera models, whose join runs the
    /// sharing and fusion modules and writes both label maps).
    pub join_threads: usize,
    /// Added to the daemon's nice value for every engine thread (`threads.engine_nice`,
    /// 0..=19), so that the IPC thread, and sensors and planners on the same host, get a core
    /// as soon as they wake, even while every engine thread computes.
    pub engine_nice: i32,
    /// `SCHED_FIFO` priority of the IPC thread (`threads.ipc_realtime_priority`, 1..=99), or
    /// `None` (0, the default): the normal time-sharing policy. Needs `CAP_SYS_NICE` or an
    /// `RLIMIT_RTPRIO` that allows it; the daemon refuses to start when the OS says no.
    pub ipc_realtime_priority: Option<u8>,
    /// The most bytes the daemon may plan at startup (`limits.memory_mib`; `None` for 0: what
    /// the host has, its `MemAvailable`).
    pub memory_limit: Option<u64>,
    /// Where `/metrics`, `/live` and `/ready` are served over HTTP (`metrics.listen`,
    /// `--metrics`); `None` (`""`, the default): not served.
    pub metrics_listen: Option<std::net::SocketAddr>,
    /// The CPUs the IPC thread may run on (`threads.affinity.ipc`); empty: any the process may.
    pub ipc_cpus: Vec<usize>,
    /// The CPUs every engine thread may run on (`threads.affinity.engine`; of the shared pool
    /// or of each stage's own); empty: any the process may.
    pub engine_cpus: Vec<usize>,
}

/// How the stages of a pair share the cores (`threads.schedule`; `service/README.md` draws
/// each on the timeline).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Schedule {
    /// Work-conserving and latency first: both branch threads and the join run their kernels on
    /// one pool of `threads.engine` engine threads, so a core that one stage leaves idle works
    /// on the other's kernels (rayon's work stealing), and one pair is computed at a time, the
    /// newest the sensor sent when the previous pair's labels are written.
    #[default]
    Shared,
    /// One pool per stage (`threads.cam120`, `threads.cam60`, `threads.join` engine threads):
    /// CAM-120 and CAM-60 run at the same time, each on its own cores, and frame n+1's
    /// branches start while frame n is in the join stage (the daemon before the shared pool).
    PerBranch,
    /// One thread runs CAM-120's branch, then CAM-60's, each on its own pool of
    /// `threads.cam120` / `threads.cam60` engine threads: the same work, pools and workspaces as
    /// [`Schedule::PerBranch`] without the overlap.
    Serial,
}

impl Schedule {
    /// The config value.
    pub const fn name(self) -> &'static str {
        match self {
            Schedule::Shared => "shared",
            Schedule::PerBranch => "per-branch",
            Schedule::Serial => "serial",
        }
    }

    /// Frame pairs the daemon holds at once, between taking a pair from the frames service and
    /// publishing its labels: one for [`Schedule::Shared`] (a pair taken later is a newer
    /// pair, and on a shared pool it would only take cores from the pair before it), two
    /// otherwise (frame n+1's branches run while frame n is joined).
    pub const fn pairs_in_flight(self) -> usize {
        match self {
            Schedule::Shared => 1,
            Schedule::PerBranch | Schedule::Serial => PAIRS_IN_FLIGHT,
        }
    }

    /// Workspaces each branch of a dual-camera model plans, one per pair it may hold results of
    /// until the join has read them: [`PAIRS_IN_FLIGHT`] for [`Schedule::PerBranch`] (frame
    /// n+1's branches run while the join reads frame n's), one otherwise (shared: one pair at
    /// a time; serial: a branch waits for the join, the same work without overlap).
    pub const fn branch_workspaces(self) -> usize {
        match self {
            Schedule::PerBranch => PAIRS_IN_FLIGHT,
            Schedule::Shared | Schedule::Serial => 1,
        }
    }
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
    /// `--wait`.
    pub ipc_wait: Option<String>,
    /// `--metrics`.
    pub metrics_listen: Option<String>,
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
            config.weights = WeightsSource::File(weights.clone());
        }
        if let Some(prefix) = &overrides.prefix {
            config.prefix = check_prefix("--prefix", prefix)?;
        }
        if let Some(wait) = &overrides.ipc_wait {
            config.ipc_wait = wait.parse().map_err(|err| ConfigLoadError::Invalid {
                key: "--wait".into(),
                reason: format!("{err}"),
            })?;
        }
        if let Some(listen) = &overrides.metrics_listen {
            config.metrics_listen = parse_listen("--metrics", listen)?;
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

    /// A finite float (an integer is taken as a float).
    fn required_float(&self, name: &str) -> Result<f64, ConfigLoadError> {
        match self.table.get(name) {
            None => Err(ConfigLoadError::Missing {
                key: self.key(name),
            }),
            Some(toml::Value::Float(value)) if value.is_finite() => Ok(*value),
            Some(toml::Value::Integer(value)) => Ok(*value as f64),
            Some(_) => Err(ConfigLoadError::WrongType {
                key: self.key(name),
                expected: "a finite number",
            }),
        }
    }

    /// An array of three finite numbers.
    fn required_vector3(&self, name: &str) -> Result<[f64; 3], ConfigLoadError> {
        let wrong = || ConfigLoadError::WrongType {
            key: self.key(name),
            expected: "an array of three finite numbers",
        };
        match self.table.get(name) {
            None => Err(ConfigLoadError::Missing {
                key: self.key(name),
            }),
            Some(toml::Value::Array(items)) if items.len() == 3 => {
                let mut out = [0.0; 3];
                for (slot, item) in out.iter_mut().zip(items) {
                    *slot = match item {
                        toml::Value::Float(v) if v.is_finite() => *v,
                        toml::Value::Integer(v) => *v as f64,
                        _ => return Err(wrong()),
                    };
                }
                Ok(out)
            }
            Some(_) => Err(wrong()),
        }
    }

    /// A camera table: `width`, `height` and its `intrinsics` sub-table.
    fn camera(&self) -> Result<((u32, u32), Intrinsics), ConfigLoadError> {
        self.allow_only(&["width", "height", "intrinsics"])?;
        let size = self.dimensions()?;
        let k = self.required_table("intrinsics")?;
        k.allow_only(&["fx", "fy", "cx", "cy", "width", "height"])?;
        let (width, height) = k.dimensions()?;
        let intrinsics = Intrinsics {
            fx: k.required_float("fx")?,
            fy: k.required_float("fy")?,
            cx: k.required_float("cx")?,
            cy: k.required_float("cy")?,
            width,
            height,
        };
        Ok((size, intrinsics))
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

    /// An array of CPU numbers, each one this process may run on (its affinity mask), without
    /// repeats; missing means `[]`.
    fn cpu_list(&self, name: &str) -> Result<Vec<usize>, ConfigLoadError> {
        let items = match self.table.get(name) {
            None => return Ok(Vec::new()),
            Some(toml::Value::Array(items)) => items,
            Some(_) => {
                return Err(ConfigLoadError::WrongType {
                    key: self.key(name),
                    expected: "an array of CPU numbers",
                });
            }
        };
        let allowed = crate::cpus::allowed_cpus().map_err(|err| ConfigLoadError::Invalid {
            key: self.key(name),
            reason: format!("the OS does not say which CPUs this process may use: {err}"),
        })?;
        let mut cpus = Vec::with_capacity(items.len());
        for item in items {
            let cpu = match item {
                toml::Value::Integer(cpu) => usize::try_from(*cpu).ok(),
                _ => None,
            };
            let Some(cpu) = cpu else {
                return Err(ConfigLoadError::WrongType {
                    key: self.key(name),
                    expected: "an array of CPU numbers",
                });
            };
            if !allowed.contains(&cpu) {
                return Err(ConfigLoadError::Invalid {
                    key: self.key(name),
                    reason: format!(
                        "CPU {cpu} is not one this process may run on ({})",
                        cpu_ranges(&allowed)
                    ),
                });
            }
            if cpus.contains(&cpu) {
                return Err(ConfigLoadError::Invalid {
                    key: self.key(name),
                    reason: format!("CPU {cpu} is listed twice"),
                });
            }
            cpus.push(cpu);
        }
        Ok(cpus)
    }

    fn size(&self) -> Result<(u32, u32), ConfigLoadError> {
        self.allow_only(&["width", "height"])?;
        self.dimensions()
    }

    /// `width` and `height`, whatever else the table holds.
    fn dimensions(&self) -> Result<(u32, u32), ConfigLoadError> {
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
    root.allow_only(&[
        "rig",
        "model",
        "inference",
        "ipc",
        "threads",
        "limits",
        "metrics",
    ])?;

    let rig = root.required_table("rig")?;
    rig.allow_only(&["name", "cam120", "cam60", "extrinsics"])?;
    let name = rig.required_string("name")?;
    let rig_name = RigName::new(name).map_err(|err| ConfigLoadError::Invalid {
        key: rig.key("name"),
        reason: err.to_string(),
    })?;
    let (size120, cam120) = rig.required_table("cam120")?.camera()?;
    let (size60, cam60) = rig.required_table("cam60")?.camera()?;
    let cameras = [size120, size60];
    let extrinsics = rig.required_table("extrinsics")?;
    extrinsics.allow_only(&["euler_xyz_rad", "translation_m"])?;
    let geometry = RigGeometry {
        cam120,
        cam60,
        euler_xyz_rad: extrinsics.required_vector3("euler_xyz_rad")?,
        translation_m: extrinsics.required_vector3("translation_m")?,
    };
    geometry
        .validate()
        .and_then(|_| geometry.homography_120_to_60(size120, size60))
        .map_err(|err| ConfigLoadError::Invalid {
            key: rig.key(&err.field),
            reason: err.reason,
        })?;

    let model = root.required_table("model")?;
    model.allow_only(&["weights"])?;
    let weights = match model.string("weights")? {
        Some(path) => {
            let path = PathBuf::from(path);
            WeightsSource::File(match base_dir {
                Some(dir) if path.is_relative() => dir.join(path),
                _ => path,
            })
        }
        None => WeightsSource::BuiltIn,
    };

    let inference = root.required_table("inference")?;
    inference.allow_only(&["mode", "cam120", "cam60"])?;
    let mode = match inference.string("mode")? {
        None => None,
        Some("baseline") => Some(InferenceMode::Baseline),
        Some("loosely") => Some(InferenceMode::LooselyCoupled),
        Some("tightly") => Some(InferenceMode::TightlyCoupled),
        Some(other) => {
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
    ipc.allow_only(&["prefix", "sensor_timeout_ms", "wait"])?;
    let prefix = check_prefix(&ipc.key("prefix"), ipc.required_string("prefix")?)?;
    let sensor_timeout_ms = ipc.required_integer("sensor_timeout_ms", 1, 3_600_000)?;
    let ipc_wait = ipc
        .required_string("wait")?
        .parse::<WaitStrategy>()
        .map_err(|err| ConfigLoadError::Invalid {
            key: ipc.key("wait"),
            reason: format!("{err}"),
        })?;

    let limits = root.required_table("limits")?;
    limits.allow_only(&["memory_mib"])?;
    let memory_limit = match limits.required_integer("memory_mib", 0, 1 << 40)? {
        0 => None,
        mib => Some((mib as u64) << 20),
    };

    let metrics = root.required_table("metrics")?;
    metrics.allow_only(&["listen"])?;
    let metrics_listen = parse_listen(&metrics.key("listen"), metrics.required_string("listen")?)?;

    let threads = root.required_table("threads")?;
    threads.allow_only(&[
        "schedule",
        "engine",
        "cam120",
        "cam60",
        "join",
        "engine_nice",
        "ipc_realtime_priority",
        "affinity",
    ])?;
    let (ipc_cpus, engine_cpus) = match threads.table("affinity")? {
        Some(affinity) => {
            affinity.allow_only(&["ipc", "engine"])?;
            (affinity.cpu_list("ipc")?, affinity.cpu_list("engine")?)
        }
        None => (Vec::new(), Vec::new()),
    };
    let schedule = match threads.required_string("schedule")? {
        "shared" => Schedule::Shared,
        "per-branch" => Schedule::PerBranch,
        "serial" => Schedule::Serial,
        other => {
            let renamed = if other == "pipelined" {
                " (\"pipelined\" is now called \"per-branch\")"
            } else {
                ""
            };
            return Err(ConfigLoadError::Invalid {
                key: threads.key("schedule"),
                reason: format!(
                    "{other:?} is not one of \"shared\", \"per-branch\", \"serial\"{renamed}"
                ),
            });
        }
    };
    let engine_threads = match threads.table.get("engine") {
        Some(toml::Value::String(all)) if all == "all" => {
            if engine_cpus.is_empty() {
                available_cpus()
            } else {
                engine_cpus.len()
            }
        }
        Some(toml::Value::Integer(_)) => {
            threads.required_integer("engine", 1, MAX_THREADS)? as usize
        }
        None => {
            return Err(ConfigLoadError::Missing {
                key: threads.key("engine"),
            });
        }
        Some(_) => {
            return Err(ConfigLoadError::WrongType {
                key: threads.key("engine"),
                expected: "an integer or \"all\"",
            });
        }
    };
    let join_threads = threads.required_integer("join", 1, MAX_THREADS)? as usize;
    let engine_nice = threads.required_integer("engine_nice", 0, 19)? as i32;
    let ipc_realtime_priority =
        match threads.required_integer("ipc_realtime_priority", 0, 99)? as u8 {
            0 => None,
            priority => Some(priority),
        };
    let threads = [
        threads.required_integer("cam120", 1, MAX_THREADS)? as usize,
        threads.required_integer("cam60", 1, MAX_THREADS)? as usize,
    ];

    Ok(ServeConfig {
        rig: rig_name,
        cameras,
        geometry,
        weights,
        mode,
        prefix,
        sensor_timeout: Duration::from_millis(sensor_timeout_ms as u64),
        ipc_wait,
        schedule,
        engine_threads,
        threads,
        join_threads,
        engine_nice,
        ipc_realtime_priority,
        memory_limit,
        metrics_listen,
        ipc_cpus,
        engine_cpus,
    })
}

/// `host:port` for the metrics server; `""` for none.
fn parse_listen(key: &str, text: &str) -> Result<Option<std::net::SocketAddr>, ConfigLoadError> {
    if text.is_empty() {
        return Ok(None);
    }
    text.parse()
        .map(Some)
        .map_err(|err| ConfigLoadError::Invalid {
            key: key.to_owned(),
            reason: format!(
                "{text:?} is not an IP address and port such as 127.0.0.1:9464 ({err})"
            ),
        })
}

/// `0-3, 6` for CPUs 0, 1, 2, 3 and 6 (sorted).
fn cpu_ranges(cpus: &[usize]) -> String {
    let mut ranges: Vec<String> = Vec::new();
    let mut i = 0;
    while i < cpus.len() {
        let start = cpus[i];
        let mut end = start;
        while i + 1 < cpus.len() && cpus[i + 1] == end + 1 {
            i += 1;
            end = cpus[i];
        }
        ranges.push(if start == end {
            start.to_string()
        } else {
            format!("{start}-{end}")
        });
        i += 1;
    }
    ranges.join(", ")
}

/// The CPUs this process may run on (its affinity mask; 1 if the OS cannot say).
fn available_cpus() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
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
    fn the_built_in_weights_are_the_shipped_loosely_coupled_model() {
        let file = WeightsSource::BuiltIn.open().unwrap();
        assert_eq!(file.path(), Path::new(BUILT_IN_WEIGHTS_NAME));
        let meta = file.metadata();
        assert_eq!(
            meta.get("semshare.mode").map(String::as_str),
            Some("loosely")
        );
        assert_eq!(
            meta.get("semshare.ffm60").map(String::as_str),
            Some("bottleneck")
        );
        assert_eq!(WeightsSource::BuiltIn.to_string(), BUILT_IN_WEIGHTS_NAME);
        let missing = WeightsSource::File(PathBuf::from("/nonexistent/w.safetensors"));
        assert!(
            missing
                .open()
                .unwrap_err()
                .to_string()
                .contains("/nonexistent/w.safetensors")
        );
    }

    #[test]
    fn the_shipped_defaults_load() {
        let config = ServeConfig::from_toml_str("", None).unwrap();
        assert_eq!(config.rig.as_str(), semshare_proto::DEFAULT_RIG_NAME);
        assert_eq!(config.cameras, [(960, 604), (960, 604)]);
        assert_eq!(config.threads, [1, 1]);
        assert_eq!(config.weights, WeightsSource::BuiltIn);
        assert_eq!(config.mode, None, "the mode comes from the weights file");
        assert_eq!(config.join_threads, 1);
        assert_eq!(config.schedule, Schedule::Shared);
        assert_eq!(config.engine_threads, available_cpus());
        assert_eq!(config.engine_nice, 5);
        assert_eq!(config.ipc_realtime_priority, None);
    }

    #[test]
    fn the_schedule_is_shared_per_branch_or_serial() {
        for (text, schedule, in_flight) in [
            ("shared", Schedule::Shared, 1),
            ("per-branch", Schedule::PerBranch, 2),
            ("serial", Schedule::Serial, 2),
        ] {
            let config =
                ServeConfig::from_toml_str(&format!("[threads]\nschedule = \"{text}\""), None)
                    .unwrap();
            assert_eq!(config.schedule, schedule);
            assert_eq!(schedule.name(), text);
            assert_eq!(schedule.pairs_in_flight(), in_flight);
        }
        let message = error("[threads]\nschedule = \"parallel\"");
        assert!(message.contains("`threads.schedule`"), "{message}");
        assert!(
            message.contains("\"shared\", \"per-branch\", \"serial\""),
            "{message}"
        );
        let renamed = error("[threads]\nschedule = \"pipelined\"");
        assert!(renamed.contains("now called \"per-branch\""), "{renamed}");
        assert!(error("[threads]\nschedule = 2").contains("`threads.schedule` must be a string"));
    }

    #[test]
    fn the_ipc_wait_is_a_strategy_from_the_file_or_the_command_line() {
        assert_eq!(
            ServeConfig::from_toml_str("", None).unwrap().ipc_wait,
            WaitStrategy::Block
        );
        let config = ServeConfig::from_toml_str("[ipc]\nwait = \"predictive\"", None).unwrap();
        assert_eq!(config.ipc_wait, WaitStrategy::Predictive);
        let message = error("[ipc]\nwait = \"busy\"");
        assert!(message.contains("`ipc.wait`"), "{message}");
        assert!(message.contains("\"busy\""), "{message}");
        let overrides = ConfigOverrides {
            ipc_wait: Some("spin".into()),
            ..ConfigOverrides::default()
        };
        assert_eq!(
            ServeConfig::load(None, &overrides).unwrap().ipc_wait,
            WaitStrategy::Spin
        );
        let overrides = ConfigOverrides {
            ipc_wait: Some("fast".into()),
            ..ConfigOverrides::default()
        };
        let message = ServeConfig::load(None, &overrides).unwrap_err().to_string();
        assert!(message.contains("`--wait`"), "{message}");
    }

    #[test]
    fn metrics_are_off_unless_an_address_is_given() {
        assert_eq!(
            ServeConfig::from_toml_str("", None).unwrap().metrics_listen,
            None
        );
        let config =
            ServeConfig::from_toml_str("[metrics]\nlisten = \"127.0.0.1:9464\"", None).unwrap();
        assert_eq!(
            config.metrics_listen,
            Some("127.0.0.1:9464".parse().unwrap())
        );
        let message = error("[metrics]\nlisten = \"localhost\"");
        assert!(message.contains("`metrics.listen`"), "{message}");
        assert!(message.contains("\"localhost\""), "{message}");
        let overrides = ConfigOverrides {
            metrics_listen: Some("[::1]:0".into()),
            ..ConfigOverrides::default()
        };
        let config = ServeConfig::load(None, &overrides).unwrap();
        assert_eq!(config.metrics_listen, Some("[::1]:0".parse().unwrap()));
        let overrides = ConfigOverrides {
            metrics_listen: Some("9464".into()),
            ..ConfigOverrides::default()
        };
        let message = ServeConfig::load(None, &overrides).unwrap_err().to_string();
        assert!(message.contains("`--metrics`"), "{message}");
    }

    #[test]
    fn the_engine_threads_are_a_count_or_all() {
        let config = ServeConfig::from_toml_str("[threads]\nengine = 3", None).unwrap();
        assert_eq!(config.engine_threads, 3);
        let config = ServeConfig::from_toml_str("[threads]\nengine = \"all\"", None).unwrap();
        assert_eq!(config.engine_threads, available_cpus());
        assert!(error("[threads]\nengine = 0").contains("`threads.engine`: 0 is outside 1..=256"));
        let message = error("[threads]\nengine = \"many\"");
        assert!(
            message.contains("`threads.engine` must be an integer or \"all\""),
            "{message}"
        );
    }

    #[test]
    fn priorities_are_bounded() {
        let config = ServeConfig::from_toml_str(
            "[threads]\nengine_nice = 0\nipc_realtime_priority = 20",
            None,
        )
        .unwrap();
        assert_eq!(config.engine_nice, 0);
        assert_eq!(config.ipc_realtime_priority, Some(20));
        assert!(error("[threads]\nengine_nice = 20").contains("`threads.engine_nice`: 20"));
        assert!(error("[threads]\nengine_nice = -1").contains("`threads.engine_nice`"));
        assert!(
            error("[threads]\nipc_realtime_priority = 100")
                .contains("`threads.ipc_realtime_priority`")
        );
    }

    #[test]
    fn the_memory_limit_is_in_mib_and_zero_means_the_host() {
        let config = ServeConfig::from_toml_str("", None).unwrap();
        assert_eq!(config.memory_limit, None);
        let config = ServeConfig::from_toml_str("[limits]\nmemory_mib = 512", None).unwrap();
        assert_eq!(config.memory_limit, Some(512 << 20));
        assert!(error("[limits]\nmemory_mib = -1").contains("`limits.memory_mib`"));
        assert!(error("[limits]\nmemory = 1").contains("limits.memory"));
    }

    #[test]
    fn affinity_lists_cpus_the_process_may_use() {
        let config = ServeConfig::from_toml_str("", None).unwrap();
        assert!(config.ipc_cpus.is_empty() && config.engine_cpus.is_empty());
        let allowed = crate::cpus::allowed_cpus().unwrap();
        let first = allowed[0];
        let config = ServeConfig::from_toml_str(
            &format!("[threads.affinity]\nipc = [{first}]\nengine = [{first}]"),
            None,
        )
        .unwrap();
        assert_eq!(
            (config.ipc_cpus, config.engine_cpus),
            (vec![first], vec![first])
        );
        assert_eq!(config.engine_threads, 1, "\"all\" = the engine's CPUs");
        let message = error("[threads.affinity]\nengine = [4096]");
        assert!(
            message.contains("`threads.affinity.engine`")
                && message.contains("CPU 4096 is not one this process may run on"),
            "{message}"
        );
        let twice = format!("[threads.affinity]\nipc = [{first}, {first}]");
        assert!(error(&twice).contains("listed twice"));
        assert!(error("[threads.affinity]\nipc = 0").contains("an array of CPU numbers"));
        assert!(error("[threads.affinity]\nipc = [-1]").contains("an array of CPU numbers"));
        assert!(error("[threads.affinity]\ncores = []").contains("threads.affinity.cores"));
        assert_eq!(cpu_ranges(&[0, 1, 2, 3, 6, 8, 9]), "0-3, 6, 8-9");
    }

    #[test]
    fn a_user_file_overrides_key_by_key() {
        let config = ServeConfig::from_toml_str(
            "[rig.cam60]\nwidth = 64\nheight = 48\n[model]\nweights = \"w.safetensors\"\n",
            Some(Path::new("/etc/semshare")),
        )
        .unwrap();
        assert_eq!(config.cameras, [(960, 604), (64, 48)]);
        assert_eq!(
            config.weights,
            WeightsSource::File(PathBuf::from("/etc/semshare/w.safetensors"))
        );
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
        assert!(error("[threads]\njoin = 0").contains("`threads.join`"));
        assert!(error("[rig]\nname = \"a/b\"").contains("`rig.name`"));
        assert!(error("[ipc]\nprefix = \"a/b\"").contains("`ipc.prefix`"));
        assert!(error("[inference]\nmode = \"fast\"").contains("`inference.mode`"));
        assert!(error("[rig.calibration]\nk = 1").contains("`rig.calibration` is unknown"));
        assert!(error("[rig.cam60.intrinsics]\nfx = -3.0").contains("`rig.cam60.intrinsics.fx`"));
        assert!(
            error("[rig.cam120.intrinsics]\ncy = \"mid\"")
                .contains("`rig.cam120.intrinsics.cy` must be a finite number")
        );
        assert!(
            error("[rig.cam120.intrinsics]\nwidth = 0").contains("`rig.cam120.intrinsics.width`")
        );
        assert!(
            error("[rig.extrinsics]\neuler_xyz_rad = [0.0, 0.1]")
                .contains("`rig.extrinsics.euler_xyz_rad` must be an array of three")
        );
        let backwards = error("[rig.extrinsics]\neuler_xyz_rad = [0.0, 3.14159, 0.0]");
        assert!(
            backwards.contains("`rig.extrinsics.euler_xyz_rad`"),
            "{backwards}"
        );
        assert!(backwards.contains("does not overlap"), "{backwards}");
    }

    #[test]
    fn the_mode_key_states_what_the_weights_must_be() {
        let config = ServeConfig::from_toml_str("[inference]\nmode = \"loosely\"", None).unwrap();
        assert_eq!(config.mode, Some(InferenceMode::LooselyCoupled));
        let config = ServeConfig::from_toml_str("[inference]\nmode = \"tightly\"", None).unwrap();
        assert_eq!(config.mode, Some(InferenceMode::TightlyCoupled));
        assert!(
            error("[inference]\nmode = 3").contains("`inference.mode` must be a string"),
            "{}",
            error("[inference]\nmode = 3")
        );
    }

    #[test]
    fn the_default_rig_is_the_authors_calibration() {
        let config = ServeConfig::from_toml_str("", None).unwrap();
        assert_eq!(config.geometry, RigGeometry::AUTHORS);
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
