//! The Zenoh session of a bridge: its configuration from a file and the command line.

use std::path::PathBuf;

/// How the bridge joins the Zenoh network. Without any of these, Zenoh's defaults hold: a
/// peer that finds other peers on the local network by multicast scouting.
#[derive(Clone, Debug, Default)]
pub struct NetworkOptions {
    /// A Zenoh configuration file (JSON5), applied first.
    pub config_file: Option<PathBuf>,
    /// `peer`, `client` or `router`.
    pub mode: Option<String>,
    /// Endpoints to connect to (`tcp/HOST:PORT`), retried until they answer.
    pub connect: Vec<String>,
    /// Endpoints to listen on (`tcp/0.0.0.0:7447`).
    pub listen: Vec<String>,
    /// Turns off multicast scouting: only the endpoints above are used.
    pub no_multicast_scouting: bool,
}

/// The configuration could not be built, or the session not opened.
#[derive(Debug, thiserror::Error)]
pub enum NetworkError {
    /// The configuration file could not be read or is not a valid Zenoh configuration.
    #[error("Zenoh configuration {path}: {message}")]
    ConfigFile {
        /// The file.
        path: PathBuf,
        /// Zenoh's reason.
        message: String,
    },
    /// A command-line value was refused by Zenoh.
    #[error("{option} {value}: {message}")]
    Option {
        /// The option.
        option: &'static str,
        /// Its value.
        value: String,
        /// Zenoh's reason.
        message: String,
    },
    /// The session could not be opened (e.g. the listen endpoint is taken).
    #[error("opening the Zenoh session failed: {0}")]
    Open(String),
}

/// Quotes `text` as a JSON5 string.
fn json_string(text: &str) -> String {
    let mut quoted = String::with_capacity(text.len() + 2);
    quoted.push('"');
    for c in text.chars() {
        match c {
            '"' => quoted.push_str("\\\""),
            '\\' => quoted.push_str("\\\\"),
            c if c.is_control() => quoted.push_str(&format!("\\u{:04x}", c as u32)),
            c => quoted.push(c),
        }
    }
    quoted.push('"');
    quoted
}

impl NetworkOptions {
    /// The Zenoh configuration: the file's (or Zenoh's defaults), then the options.
    pub fn config(&self) -> Result<zenoh::Config, NetworkError> {
        let mut config = match &self.config_file {
            Some(path) => {
                zenoh::Config::from_file(path).map_err(|error| NetworkError::ConfigFile {
                    path: path.clone(),
                    message: error.to_string(),
                })?
            }
            None => zenoh::Config::default(),
        };
        let mut insert = |option: &'static str, key: &str, value: String, shown: String| {
            config
                .insert_json5(key, &value)
                .map_err(|error| NetworkError::Option {
                    option,
                    value: shown,
                    message: error.to_string(),
                })
        };
        if let Some(mode) = &self.mode {
            insert("--mode", "mode", json_string(mode), mode.clone())?;
        }
        let list = |endpoints: &[String]| {
            let quoted: Vec<String> = endpoints.iter().map(|e| json_string(e)).collect();
            format!("[{}]", quoted.join(","))
        };
        if !self.connect.is_empty() {
            insert(
                "--connect",
                "connect/endpoints",
                list(&self.connect),
                self.connect.join(" "),
            )?;
            // Retried quickly after a peer restarts: a bridge killed and started again is
            // back within a second, not after Zenoh's default back-off of up to 4 s.
            insert(
                "--connect",
                "connect/retry",
                "{period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2}".to_owned(),
                self.connect.join(" "),
            )?;
        }
        if !self.listen.is_empty() {
            insert(
                "--listen",
                "listen/endpoints",
                list(&self.listen),
                self.listen.join(" "),
            )?;
        }
        if self.no_multicast_scouting {
            insert(
                "--no-multicast-scouting",
                "scouting/multicast/enabled",
                "false".to_owned(),
                "false".to_owned(),
            )?;
        }
        Ok(config)
    }

    /// Opens the session.
    pub fn open(&self) -> Result<zenoh::Session, NetworkError> {
        use zenoh::Wait;
        let config = self.config()?;
        zenoh::open(config)
            .wait()
            .map_err(|error| NetworkError::Open(error.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_reach_the_configuration() {
        let options = NetworkOptions {
            mode: Some("client".into()),
            connect: vec!["tcp/127.0.0.1:7447".into()],
            listen: vec!["tcp/127.0.0.1:7448".into()],
            no_multicast_scouting: true,
            ..NetworkOptions::default()
        };
        let config = options.config().unwrap();
        let json = format!("{config}");
        assert!(json.contains("tcp/127.0.0.1:7447"), "{json}");
        assert!(json.contains("tcp/127.0.0.1:7448"), "{json}");
    }

    #[test]
    fn bad_values_name_the_option() {
        let options = NetworkOptions {
            mode: Some("satellite".into()),
            ..NetworkOptions::default()
        };
        let error = options.config().unwrap_err().to_string();
        assert!(error.starts_with("--mode satellite"), "{error}");
        let options = NetworkOptions {
            config_file: Some("/nonexistent/zenoh.json5".into()),
            ..NetworkOptions::default()
        };
        let error = options.config().unwrap_err().to_string();
        assert!(error.contains("/nonexistent/zenoh.json5"), "{error}");
    }

    #[test]
    fn strings_are_quoted_for_json5() {
        assert_eq!(json_string(r#"a"b\c"#), r#""a\"b\\c""#);
    }
}
