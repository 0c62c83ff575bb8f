//! Presets: the TOML files under `model/` that hold a scenario, its noise and the
//! vehicle and baseline-controller parameters. Unknown fields, wrong types and invalid
//! values are errors that name the field and the file.
//!
//! The presets shipped in `model/` are also compiled into the binary, so `stac` works
//! from any directory; `--preset FILE` reads a file instead (a path that does not exist
//! but names a shipped preset, like `model/stac.toml`, gets the compiled-in copy).
//!
//! A preset may start with `extends = "reach.toml"`: the base preset (a file beside it,
//! or a shipped one of that name) is read first and this file's tables are merged into
//! it, key by key, so model presets (`stac.toml`, …) state only what they change.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::control::PdGains;
use crate::env::{ScenarioConfig, ScenarioKind};
use crate::error::ConfigError;
use crate::mpc::MpcConfig;
use crate::nets::NetConfig;
pub mod ppo;

use ppo::PpoConfig;
use crate::quadrotor::QuadrotorParams;
use crate::stability::StabilityConfig;

/// One preset file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Preset {
    /// The vehicle (`[quadrotor]`, docs/design.md, "Vehicle and tangent chart"); defaults to
    /// the authors' model.
    #[serde(default)]
    pub quadrotor: QuadrotorParams,
    /// The task (`[scenario]`, docs/design.md, "Scenarios, noise, reward, observation").
    pub scenario: ScenarioConfig,
    /// Gains of the classical PD baseline (`[pd]`).
    #[serde(default)]
    pub pd: PdGains,
    /// The MPC and its cost parameterisation (`[mpc]`, docs/design.md, "The differentiable
    /// MPC").
    #[serde(default)]
    pub mpc: MpcConfig,
    /// The policy network (`[net]`, docs/design.md, "The networks"); absent in scenario
    /// presets and `fixed-mpc`.
    #[serde(default)]
    pub net: Option<NetConfig>,
    /// The certificate and its regulariser (`[stability]`, docs/design.md, "The certificate").
    #[serde(default)]
    pub stability: StabilityConfig,
    /// PPO (`[ppo]`, docs/design.md, "PPO").
    #[serde(default)]
    pub ppo: PpoConfig,
}

/// `model/reach.toml`, compiled in.
pub const REACH_TOML: &str = include_str!("../model/reach.toml");
/// `model/obstacle.toml`, compiled in.
pub const OBSTACLE_TOML: &str = include_str!("../model/obstacle.toml");

/// Every shipped preset by file name.
pub const SHIPPED: &[(&str, &str)] = &[
    ("reach.toml", REACH_TOML),
    ("obstacle.toml", OBSTACLE_TOML),
    ("stac.toml", include_str!("../model/stac.toml")),
    ("vanilla.toml", include_str!("../model/vanilla.toml")),
    ("acmpc.toml", include_str!("../model/acmpc.toml")),
    ("fixed-mpc.toml", include_str!("../model/fixed-mpc.toml")),
    ("stac-net.toml", include_str!("../model/stac-net.toml")),
    ("stac-obstacle.toml", include_str!("../model/stac-obstacle.toml")),
    ("vanilla-obstacle.toml", include_str!("../model/vanilla-obstacle.toml")),
    ("acmpc-obstacle.toml", include_str!("../model/acmpc-obstacle.toml")),
    ("fixed-mpc-obstacle.toml", include_str!("../model/fixed-mpc-obstacle.toml")),
    ("stac-certified.toml", include_str!("../model/stac-certified.toml")),
    ("stac-shared.toml", include_str!("../model/stac-shared.toml")),
    ("stac-shared-obstacle.toml", include_str!("../model/stac-shared-obstacle.toml")),
    ("vanilla-matched.toml", include_str!("../model/vanilla-matched.toml")),
    ("vanilla-matched-obstacle.toml", include_str!("../model/vanilla-matched-obstacle.toml")),
    ("stac-certified-obstacle.toml", include_str!("../model/stac-certified-obstacle.toml")),
    ("paper-stac.toml", include_str!("../model/paper-stac.toml")),
    ("paper-vanilla.toml", include_str!("../model/paper-vanilla.toml")),
    ("paper-acmpc.toml", include_str!("../model/paper-acmpc.toml")),
    ("paper-stac-obstacle.toml", include_str!("../model/paper-stac-obstacle.toml")),
    ("paper-vanilla-obstacle.toml", include_str!("../model/paper-vanilla-obstacle.toml")),
    ("paper-acmpc-obstacle.toml", include_str!("../model/paper-acmpc-obstacle.toml")),
    ("paper-size.toml", include_str!("../model/paper-size.toml")),
];

/// Shipped files that are only bases for others (no `[scenario]` of their own).
pub const PARTIAL: &[&str] = &["stac-net.toml", "paper-size.toml"];

fn shipped(name: &str) -> Option<&'static str> {
    SHIPPED.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

/// Merges `over` into `base`, table by table.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// The TOML table of `text` with its `extends` chain resolved (at most 8 deep).
/// `extends` is a preset file name or a list of them, merged in order (later wins), and
/// the file's own tables last.
fn resolve(text: &str, origin: &Path, depth: usize) -> Result<toml::Table, ConfigError> {
    let parse_err = |e: String| ConfigError::Parse { path: origin.to_path_buf(), message: e };
    let mut table: toml::Table = toml::from_str(text).map_err(|e| parse_err(e.to_string()))?;
    let Some(bases) = table.remove("extends") else { return Ok(table) };
    let bases: Vec<String> = match bases {
        toml::Value::String(s) => vec![s],
        toml::Value::Array(a) => a.into_iter().map(|v| v.as_str().map(str::to_string)).collect::<Option<_>>().ok_or_else(|| parse_err("`extends` must list preset file names".into()))?,
        _ => return Err(parse_err("`extends` must be a preset file name or a list of them".into())),
    };
    if depth >= 8 {
        return Err(parse_err(format!("`extends = {bases:?}` nests more than 8 presets deep")));
    }
    let mut merged = toml::Table::new();
    for base in bases {
        let beside = origin.parent().map(|d| d.join(&base)).unwrap_or_else(|| PathBuf::from(&base));
        let (base_text, base_origin) = match std::fs::read_to_string(&beside) {
            Ok(t) => (t, beside),
            Err(_) => match shipped(&base) {
                Some(t) => (t.to_string(), PathBuf::from("model").join(&base)),
                None => return Err(parse_err(format!("`extends = \"{base}\"`: no file {} and no shipped preset of that name", beside.display()))),
            },
        };
        merge(&mut merged, resolve(&base_text, &base_origin, depth + 1)?);
    }
    merge(&mut merged, table);
    Ok(merged)
}

impl Preset {
    /// Parses preset text; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        let table = resolve(text, origin, 0)?;
        let preset: Preset = table
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Parse { path: origin.to_path_buf(), message: e.to_string() })?;
        preset.validate().map_err(|e| ConfigError::InFile { path: origin.to_path_buf(), inner: Box::new(e) })?;
        Ok(preset)
    }

    /// Reads and parses a preset file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) => match path.file_name().and_then(|n| n.to_str()).and_then(shipped) {
                Some(t) if e.kind() == std::io::ErrorKind::NotFound => t.to_string(),
                _ => return Err(ConfigError::Read { path: path.to_path_buf(), source: e }),
            },
        };
        Self::from_toml(&text, path)
    }

    /// The shipped default preset of a scenario (`model/<name>.toml`).
    pub fn builtin(kind: ScenarioKind) -> Self {
        let (text, name) = match kind {
            ScenarioKind::Reach => (REACH_TOML, "model/reach.toml"),
            ScenarioKind::Obstacle => (OBSTACLE_TOML, "model/obstacle.toml"),
        };
        Self::from_toml(text, &PathBuf::from(name)).expect("shipped presets are valid (tested)")
    }

    /// Checks every section. Every real number anywhere in a preset must be finite (TOML
    /// allows `nan` and `inf`); the sections then check their own ranges.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let table = toml::Value::try_from(self).map_err(|e| ConfigError::InvalidField { field: "preset".into(), reason: e.to_string() })?;
        if let Some((field, v)) = first_non_finite(&table, "") {
            return Err(ConfigError::InvalidField { field, reason: format!("must be a finite number, got {v}") });
        }
        self.quadrotor.validate()?;
        self.scenario.validate()?;
        self.pd.validate()?;
        self.mpc.validate()?;
        self.mpc.terminal_metric(&self.quadrotor)?;
        if let Some(net) = &self.net {
            net.validate()?;
        }
        self.stability.validate()?;
        self.ppo.validate()
    }
}

impl Preset {
    /// This preset with `KEY=VALUE` overrides applied (`--set`): KEY is a dotted field
    /// path (`mpc.p_form`, `scenario.noise`), VALUE a TOML value (`"target-offset"`, `0.0`,
    /// `[1.0, 2.0]`; a bare word is read as a string). A number given for an array field
    /// sets every entry (`scenario.noise=0` is noise-free). The result is validated; an
    /// unknown field or a wrong type is an error that names the override.
    pub fn with_overrides(&self, sets: &[String]) -> Result<Self, ConfigError> {
        if sets.is_empty() {
            return Ok(self.clone());
        }
        let bad = |set: &str, reason: String| ConfigError::InvalidField { field: format!("--set {set}"), reason };
        let mut root = toml::Value::try_from(self).map_err(|e| bad("", e.to_string()))?;
        for set in sets {
            let (key, raw) = set.split_once('=').ok_or_else(|| bad(set, "expected KEY=VALUE, e.g. mpc.p_form=target-offset".into()))?;
            let key = key.trim();
            let raw = raw.trim();
            let value: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
                Ok(mut t) => t.remove("v").expect("parsed `v = …`"),
                Err(_) => toml::Value::String(raw.to_string()),
            };
            let parts: Vec<&str> = key.split('.').collect();
            let (last, path) = parts.split_last().expect("split yields one part");
            let mut node = &mut root;
            for (i, part) in path.iter().enumerate() {
                node = node
                    .as_table_mut()
                    .and_then(|t| t.get_mut(*part))
                    .filter(|v| v.is_table())
                    .ok_or_else(|| bad(set, format!("no table `{}` in the preset", parts[..=i].join("."))))?;
            }
            let slot = node.as_table_mut().and_then(|t| t.get_mut(*last)).ok_or_else(|| bad(set, format!("no field `{key}` in the preset")))?;
            *slot = match (&*slot, value) {
                (toml::Value::Array(a), v @ (toml::Value::Float(_) | toml::Value::Integer(_))) => {
                    let x = match (v, a.first()) {
                        (toml::Value::Integer(n), Some(toml::Value::Float(_))) => toml::Value::Float(n as f64),
                        (other, _) => other,
                    };
                    toml::Value::Array(vec![x; a.len()])
                }
                (toml::Value::Float(_), toml::Value::Integer(n)) => toml::Value::Float(n as f64),
                (_, v) => v,
            };
        }
        let preset: Preset = root.try_into().map_err(|e: toml::de::Error| bad(&sets.join(" "), e.to_string()))?;
        preset.validate()?;
        Ok(preset)
    }
}

/// The dotted path and value of the first non-finite float in `v`.
fn first_non_finite(v: &toml::Value, path: &str) -> Option<(String, f64)> {
    let join = |k: &str| if path.is_empty() { k.to_string() } else { format!("{path}.{k}") };
    match v {
        toml::Value::Float(f) if !f.is_finite() => Some((path.to_string(), *f)),
        toml::Value::Table(t) => t.iter().find_map(|(k, v)| first_non_finite(v, &join(k))),
        toml::Value::Array(a) => a.iter().enumerate().find_map(|(i, v)| first_non_finite(v, &format!("{path}[{i}]"))),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_presets_parse_and_match_the_spec_defaults() {
        let reach = Preset::builtin(ScenarioKind::Reach);
        assert_eq!(reach.scenario, ScenarioConfig::for_kind(ScenarioKind::Reach));
        assert_eq!(reach.quadrotor, QuadrotorParams::default());
        let obstacle = Preset::builtin(ScenarioKind::Obstacle);
        assert_eq!(obstacle.scenario, ScenarioConfig::for_kind(ScenarioKind::Obstacle));
        assert_eq!(obstacle.pd, PdGains::default());
        // The one difference: the shipped obstacle weight (10 000) against the default a
        // preset that leaves it out gets (1000).
        let shipped = MpcConfig { obstacle_weight: 10_000.0, ..MpcConfig::default() };
        assert_eq!(reach.mpc, shipped);
        assert_eq!(obstacle.mpc, shipped);
    }

    #[test]
    fn every_shipped_model_preset_resolves_and_validates() {
        for (name, text) in SHIPPED.iter().filter(|(n, _)| !PARTIAL.contains(n)) {
            let p = Preset::from_toml(text, &Path::new("model").join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
            let wants_net = !name.contains("fixed-mpc") && !matches!(*name, "reach.toml" | "obstacle.toml");
            assert_eq!(p.net.is_some(), wants_net, "{name}");
            assert_eq!(p.scenario.kind == ScenarioKind::Obstacle, name.contains("obstacle"), "{name}");
            if name.starts_with("paper-") {
                assert_eq!((p.ppo.n_envs, p.ppo.minibatches, p.ppo.learning_rate), (2048, 25, 1e-3), "{name}");
            }
            if name.contains("vanilla") || name.contains("acmpc") {
                assert_eq!(p.stability.coef, 0.0, "{name}");
            } else if wants_net {
                // The tight static-map log-barrier, a scale-free form: coef 1.
                assert_eq!((p.stability.coef, p.stability.form), (1.0, crate::stability::RegulariserForm::Tight), "{name}");
            }
        }
        // The obstacle model presets keep the obstacle scenario's own fields.
        let stac_obstacle = Preset::from_toml(shipped("stac-obstacle.toml").unwrap(), Path::new("model/stac-obstacle.toml")).unwrap();
        assert_eq!(stac_obstacle.scenario, ScenarioConfig::for_kind(ScenarioKind::Obstacle));
    }

    #[test]
    fn extends_of_a_missing_base_is_a_clear_error() {
        let err = Preset::from_toml("extends = \"nope.toml\"\n", Path::new("/tmp/x.toml")).unwrap_err().to_string();
        assert!(err.contains("nope.toml") && err.contains("no shipped preset"), "{err}");
    }

    #[test]
    fn unknown_field_is_an_error_naming_field_and_file() {
        let text = REACH_TOML.replace("mass_kg", "masss_kg");
        let err = Preset::from_toml(&text, Path::new("my.toml")).unwrap_err().to_string();
        assert!(err.contains("my.toml") && err.contains("masss_kg"), "{err}");
    }

    #[test]
    fn wrong_type_is_an_error_naming_field_and_file() {
        let text = REACH_TOML.replace("episode_steps = 200", "episode_steps = \"long\"");
        assert_ne!(text, REACH_TOML);
        let err = Preset::from_toml(&text, Path::new("bad.toml")).unwrap_err().to_string();
        assert!(err.contains("bad.toml") && err.contains("episode_steps"), "{err}");
    }

    #[test]
    fn invalid_value_is_an_error_naming_field_and_file() {
        let text = REACH_TOML.replace("mass_kg = 1.4", "mass_kg = -1.0");
        assert_ne!(text, REACH_TOML);
        let err = Preset::from_toml(&text, Path::new("neg.toml")).unwrap_err().to_string();
        assert!(err.contains("neg.toml") && err.contains("quadrotor.mass_kg"), "{err}");
    }

    #[test]
    fn overrides_set_fields_broadcast_scalars_and_name_bad_keys() {
        let base = Preset::builtin(ScenarioKind::Obstacle);
        let p = base.with_overrides(&["mpc.p_form=target-offset".into(), "scenario.noise=0".into(), "ppo.n_envs=4".into()]).unwrap();
        assert_eq!(p.mpc.p_form, crate::mpc::PForm::TargetOffset);
        assert_eq!(p.scenario.noise, [0.0; 12]);
        assert_eq!(p.ppo.n_envs, 4);
        assert_eq!((p.quadrotor, p.scenario.disturbance), (base.quadrotor.clone(), base.scenario.disturbance));
        for bad in ["mpc.nope=1", "nope.x=1", "mpc.p_form=sideways", "scenario.noise=-1", "mpc.horizon"] {
            let err = base.with_overrides(&[bad.into()]).unwrap_err().to_string();
            assert!(err.contains("--set") || err.contains("noise"), "{bad}: {err}");
        }
    }

    #[test]
    fn missing_file_is_a_clear_error() {
        let err = Preset::load(Path::new("/nonexistent/preset.toml")).unwrap_err().to_string();
        assert!(err.contains("cannot read preset /nonexistent/preset.toml"), "{err}");
    }
}
