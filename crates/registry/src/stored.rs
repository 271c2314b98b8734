//! The stored form of a trained model: a tagged JSON document listing the members' configs, and
//! their weights in the [`crate::ensemble`] container (one member for a single model).
//!
//! ```text
//! config_json = {"format": "bridge-ope.model/2", "members": [<member config>, …]}
//! weights     = OPEENS01 container of the members' safetensors blobs, in the same order
//! ```
//! Models stored before the tag existed (a kind's own config for a single model, or
//! `{"ensemble": ["<member config>", …]}`) still load.

use ope_core::ModelError;
use serde::{Deserialize, Serialize};

use crate::ensemble::{pack, unpack};
use crate::TrainedMember;

/// The tag of the current format.
const FORMAT: &str = "bridge-ope.model/2";

#[derive(Serialize, Deserialize)]
struct StoredModel {
    format: String,
    members: Vec<serde_json::Value>,
}

/// The untagged ensemble form written before [`FORMAT`].
#[derive(Deserialize)]
struct LegacyEnsemble {
    ensemble: Vec<String>,
}

/// The config JSON and weights blob of `members`.
pub(crate) fn encode(members: &[TrainedMember]) -> Result<(String, Vec<u8>), ModelError> {
    let configs = members
        .iter()
        .map(|m| serde_json::from_str(&m.config_json))
        .collect::<Result<Vec<serde_json::Value>, _>>()
        .map_err(|e| ModelError::Checkpoint(format!("a member config is not JSON: {e}")))?;
    let json = serde_json::to_string(&StoredModel { format: FORMAT.into(), members: configs }).expect("plain data");
    let blobs: Vec<&[u8]> = members.iter().map(|m| m.weights.as_slice()).collect();
    Ok((json, pack(&blobs)))
}

/// The members' config JSON and weights of a stored model, in either format.
pub(crate) fn decode<'a>(config_json: &str, weights: &'a [u8]) -> Result<Vec<(String, &'a [u8])>, ModelError> {
    let value: serde_json::Value = serde_json::from_str(config_json)
        .map_err(|e| ModelError::Checkpoint(format!("model config is not JSON: {e}")))?;
    let configs: Vec<String> = match value.get("format").and_then(|f| f.as_str()) {
        Some(FORMAT) => {
            let stored: StoredModel =
                serde_json::from_value(value).map_err(|e| ModelError::Checkpoint(format!("model config: {e}")))?;
            stored.members.iter().map(|m| m.to_string()).collect()
        }
        Some(other) => {
            return Err(ModelError::Checkpoint(format!(
                "stored model format {other:?} is not supported (expected {FORMAT:?})"
            )))
        }
        None => match serde_json::from_value::<LegacyEnsemble>(value) {
            Ok(legacy) => legacy.ensemble,
            Err(_) => return Ok(vec![(config_json.to_string(), weights)]),
        },
    };
    let blobs = unpack(weights)?;
    if blobs.len() != configs.len() || blobs.is_empty() {
        return Err(ModelError::Checkpoint(format!(
            "{} member configs but {} weight blobs",
            configs.len(),
            blobs.len()
        )));
    }
    Ok(configs.into_iter().zip(blobs).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn member(config: &str, weights: &[u8]) -> TrainedMember {
        TrainedMember { config_json: config.into(), weights: weights.to_vec(), metrics: serde_json::Value::Null }
    }

    #[test]
    fn round_trips_and_reads_the_untagged_forms() {
        let (json, weights) = encode(&[member(r#"{"a":1}"#, b"xy"), member(r#"{"a":2}"#, b"z")]).unwrap();
        assert!(json.contains(FORMAT));
        let decoded = decode(&json, &weights).unwrap();
        assert_eq!(
            decoded,
            vec![(r#"{"a":1}"#.to_string(), b"xy".as_slice()), (r#"{"a":2}"#.to_string(), b"z".as_slice())]
        );
        // A legacy single model: its own config and raw weights.
        assert_eq!(decode(r#"{"a":1}"#, b"raw").unwrap(), vec![(r#"{"a":1}"#.to_string(), b"raw".as_slice())]);
        let legacy = serde_json::json!({"ensemble": [r#"{"a":1}"#]}).to_string();
        assert_eq!(decode(&legacy, &pack(&[b"w"])).unwrap().len(), 1);
        assert!(decode(r#"{"format":"bridge-ope.model/9","members":[]}"#, &weights).is_err());
        assert!(decode(&json, &pack(&[b"w"])).is_err(), "one blob for two members");
    }
}
