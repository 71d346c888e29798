//! TOML overlays of a [`SlamConfig`]: merging, unknown and removed keys.
//!
//! An overlay is merged into the preset's TOML table key by key (tables recursively, enum
//! values and everything else replaced whole), then deserialised and validated. A key that no
//! field has is found by comparing the overlay with a reference table in which every
//! optional field is set ([`key_reference`]); a key listed in [`REMOVED_KEYS`] gets its note.

use super::{
    ConfigError, DEFAULT_BACKEND_ITERS, DEFAULT_FRONTEND_ITERS, DEFAULT_REUSE_TOL_CELLS,
    STRING_SOURCE, SlamConfig, TUM_CROP,
};

/// Keys that were settings of earlier configurations, with what to use instead. An overlay
/// that gives one is refused with the note ([`ConfigError::RemovedKey`]).
pub const REMOVED_KEYS: &[(&str, &str)] = &[
    (
        "frontend.iters1",
        "the frontend runs `system.frontend_iters` update rounds per keyframe",
    ),
    (
        "frontend.iters2",
        "the frontend runs `system.frontend_iters` update rounds per keyframe",
    ),
    (
        "backend.steps_first",
        "each global pass runs `system.backend_iters` update rounds",
    ),
    (
        "backend.steps_second",
        "each global pass runs `system.backend_iters` update rounds",
    ),
    (
        "ba.eta_scale",
        "the update operator gives the depth damping (`system.operator.eta` for the \
         weight-free one)",
    ),
    (
        "ba.eta_floor",
        "the update operator gives the depth damping (`system.operator.eta` for the \
         weight-free one)",
    ),
    (
        "ba.min_depth",
        "the validity threshold is the depth ratio `ba.min_depth_ratio`",
    ),
    (
        "ba.alpha_depth",
        "the sensor-depth weight is `system.alpha_depth`",
    ),
    ("system.huber_px", "the Huber threshold is `ba.huber_px`"),
    (
        "corr.frontend",
        "the correlation implementation is not configurable",
    ),
    (
        "corr.backend",
        "the correlation implementation is not configurable",
    ),
    ("graph.upsample", "depth is kept at the 1/8 grid resolution"),
];

/// A reference config whose optional fields are all present, so every valid key appears in
/// its TOML form.
pub(super) fn key_reference() -> Result<toml::Table, ConfigError> {
    let mut r = SlamConfig::default();
    r.input.crop = Some(TUM_CROP);
    r.input.max_frames = Some(1);
    r.system.frontend_iters = Some(DEFAULT_FRONTEND_ITERS);
    r.system.backend_iters = Some(DEFAULT_BACKEND_ITERS);
    r.system.reuse_tol_cells = Some(DEFAULT_REUSE_TOL_CELLS);
    r.backend.every = Some(1);
    r.backend.proximity = Some(true);
    r.backend.retrieval = Some(true);
    r.update.weights = Some(std::path::PathBuf::from("weights"));
    r.update.threads = Some(1);
    to_table(&r)
}

pub(super) fn to_table(c: &SlamConfig) -> Result<toml::Table, ConfigError> {
    toml::Table::try_from(c).map_err(|e| ConfigError::Parse {
        file: STRING_SOURCE.to_string(),
        message: e.to_string(),
    })
}

/// Dotted path of the first key of `overlay` that `reference` lacks. Enum values (such as
/// `input.resize`) are checked by serde instead, since their keys depend on the variant.
fn find_unknown_key(
    overlay: &toml::Table,
    reference: &toml::Table,
    prefix: &str,
) -> Option<String> {
    for (k, v) in overlay {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match (reference.get(k), v) {
            (None, _) => return Some(path),
            (Some(toml::Value::Table(r)), toml::Value::Table(o)) if !is_enum_key(&path) => {
                if let Some(p) = find_unknown_key(o, r, &path) {
                    return Some(p);
                }
            }
            _ => {}
        }
    }
    None
}

/// Keys holding an enum value (tables whose keys are variant names).
pub(super) fn is_enum_key(path: &str) -> bool {
    path == "input.resize"
}

/// Merges `overlay` into `base`: tables key by key, other values replaced (enum values are
/// replaced whole).
fn merge(base: &mut toml::Table, overlay: toml::Table, prefix: &str) {
    for (k, v) in overlay {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) if !is_enum_key(&path) => {
                merge(b, o, &path)
            }
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

pub(super) fn overlay(base: SlamConfig, text: &str, file: &str) -> Result<SlamConfig, ConfigError> {
    let parse_err = |message: String| ConfigError::Parse {
        file: file.to_string(),
        message,
    };
    let table: toml::Table = toml::from_str(text).map_err(|e| parse_err(e.to_string()))?;
    // Types (with line and column) and unknown keys are checked on the text itself (every
    // section denies unknown fields). Only when it is rejected is the text compared with the
    // reference table, to name an unknown key by its dotted path: an optional key that
    // `key_reference` forgets to set then cannot be refused as unknown.
    if let Err(e) = toml::from_str::<SlamConfig>(text) {
        if let Some(key) = find_unknown_key(&table, &key_reference()?, "") {
            if let Some((_, note)) = REMOVED_KEYS.iter().find(|(k, _)| *k == key) {
                return Err(ConfigError::RemovedKey {
                    file: file.to_string(),
                    key,
                    note: note.to_string(),
                });
            }
            return Err(ConfigError::UnknownKey {
                file: file.to_string(),
                key,
            });
        }
        return Err(parse_err(e.to_string()));
    }
    let mut merged = to_table(&base)?;
    merge(&mut merged, table, "");
    let config: SlamConfig = merged
        .try_into()
        .map_err(|e: toml::de::Error| parse_err(e.to_string()))?;
    config.validate()?;
    Ok(config)
}
