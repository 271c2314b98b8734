//! Datasets as users often have them: the arrays of the D4RL/Minari transition layout in an NPZ
//! file (`np.savez` or `np.savez_compressed`), one row per transition.
//!
//! | array | shape | |
//! |---|---|---|
//! | `observations` | `(n, d)` or `(n,)` | float |
//! | `actions` | `(n, k)` or `(n,)` | float |
//! | `rewards` | `(n,)` or `(n, 1)` | float |
//! | `next_observations` | like `observations` | float |
//! | `terminals` | `(n,)` | bool, integer or float (non-zero: the MDP ended after the step) |
//! | `timeouts` | `(n,)`, optional | the same (a time limit cut the episode after the step) |
//! | `behavior_log_probs` or `infos/action_log_probs` | `(n,)`, optional | log μ(a\|s) |
//!
//! An episode ends at a terminal or a timeout, or at the last row; the rows go through the same
//! checks as a Step stream (`crate::transitions`). [`crate::read_hdf5`] reads the same arrays
//! from an HDF5 file.

use std::io::{Cursor, Read};

use ope_core::Dataset;

use crate::transitions::{Array, TransitionArrays};
use crate::IngestError;

/// Bounds on what [`read_npz`] accepts, so that a hostile file cannot exhaust memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NpzLimits {
    /// Maximum number of rows ([`ope_core::DatasetError::TooLarge`] past that).
    pub max_steps: usize,
    /// Maximum decompressed size of one array file in the archive.
    pub max_array_bytes: usize,
    /// Maximum size of the dataset's columns (see [`StepsBuilder::with_max_bytes`]).
    pub max_dataset_bytes: usize,
}

impl Default for NpzLimits {
    /// Ten million rows, 4 GiB per array and of decoded columns.
    fn default() -> Self {
        NpzLimits { max_steps: 10_000_000, max_array_bytes: 4 << 30, max_dataset_bytes: 4 << 30 }
    }
}

fn array_error(name: &str, reason: impl std::fmt::Display) -> IngestError {
    IngestError::NpzArray { name: name.to_string(), reason: reason.to_string() }
}

/// Reads the `.npy` member `name` of the archive, or `None` when the archive has no such member.
fn read_array(
    archive: &mut zip::ZipArchive<Cursor<&[u8]>>,
    name: &str,
    limits: &NpzLimits,
) -> Result<Option<Array>, IngestError> {
    let mut file = match archive.by_name(&format!("{name}.npy")) {
        Ok(file) => file,
        Err(zip::result::ZipError::FileNotFound) => return Ok(None),
        Err(e) => return Err(array_error(name, e)),
    };
    let too_large = || IngestError::NpzArrayTooLarge { name: name.to_string(), limit: limits.max_array_bytes };
    if file.size() > limits.max_array_bytes as u64 {
        return Err(too_large());
    }
    // The declared size is the file's word: read no more than the limit whatever it says.
    let mut bytes = Vec::with_capacity(file.size() as usize);
    (&mut file).take(limits.max_array_bytes as u64 + 1).read_to_end(&mut bytes).map_err(|e| array_error(name, e))?;
    if bytes.len() > limits.max_array_bytes {
        return Err(too_large());
    }
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| array_error(name, format!("not a .npy array: {e}")))?;
    if npy.order() == npyz::Order::Fortran && npy.shape().len() > 1 {
        return Err(array_error(name, "is in Fortran (column-major) order; save it with np.ascontiguousarray"));
    }
    let shape = npy.shape().to_vec();
    let dtype = npy.dtype().descr();
    let values: Vec<f64> = match dtype.as_str() {
        "'<f4'" | "'|f4'" => npy.into_vec::<f32>().map(|v| v.into_iter().map(f64::from).collect()),
        "'<f8'" | "'|f8'" => npy.into_vec::<f64>(),
        "'|b1'" => npy.into_vec::<bool>().map(|v| v.into_iter().map(|b| if b { 1.0 } else { 0.0 }).collect()),
        "'|u1'" => npy.into_vec::<u8>().map(|v| v.into_iter().map(f64::from).collect()),
        "'|i1'" => npy.into_vec::<i8>().map(|v| v.into_iter().map(f64::from).collect()),
        "'<i4'" => npy.into_vec::<i32>().map(|v| v.into_iter().map(f64::from).collect()),
        "'<i8'" => npy.into_vec::<i64>().map(|v| v.into_iter().map(|x| x as f64).collect()),
        other => {
            return Err(array_error(
                name,
                format!(
                "has dtype {other}; expected little-endian float32/float64, or bool/int8/uint8/int32/int64 for flags"
            ),
            ))
        }
    }
    .map_err(|e| array_error(name, format!("the data does not decode: {e}")))?;
    Ok(Some(Array { values, shape }))
}

/// Reads an NPZ file of the D4RL/Minari transition layout (see the module docs).
pub fn read_npz(bytes: &[u8], limits: NpzLimits) -> Result<Dataset, IngestError> {
    let mut archive =
        zip::ZipArchive::new(Cursor::new(bytes)).map_err(|e| IngestError::NpzArchive { reason: e.to_string() })?;
    let mut required = |name: &str| -> Result<Array, IngestError> {
        read_array(&mut archive, name, &limits)?.ok_or_else(|| {
            array_error(
                name,
                "is missing (an NPZ dataset holds observations, actions, rewards, next_observations and terminals)",
            )
        })
    };
    let observations = required("observations")?;
    let actions = required("actions")?;
    let rewards = required("rewards")?;
    let next_observations = required("next_observations")?;
    let terminals = required("terminals")?;
    let timeouts = read_array(&mut archive, "timeouts", &limits)?;
    let log_probs = match read_array(&mut archive, "behavior_log_probs", &limits)? {
        Some(a) => Some(("behavior_log_probs", a)),
        None => read_array(&mut archive, "infos/action_log_probs", &limits)?.map(|a| ("infos/action_log_probs", a)),
    };

    let arrays = TransitionArrays { observations, actions, rewards, next_observations, terminals, timeouts, log_probs };
    arrays.into_dataset(limits.max_steps, limits.max_dataset_bytes, &|name, reason| array_error(name, reason))
}

#[cfg(test)]
mod tests {
    use std::io::Write;

    use ope_core::DatasetError;
    use zip::write::SimpleFileOptions;

    use super::*;

    /// A `.npy` file (format 1.0) of little-endian `descr` values given as raw bytes.
    fn npy(descr: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
        let shape = match shape {
            [n] => format!("({n},)"),
            dims => format!("({})", dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
        };
        let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend((header.len() as u16).to_le_bytes());
        out.extend(header.as_bytes());
        out.extend(data);
        out
    }

    fn f32s(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    fn archive(members: &[(&str, Vec<u8>)], method: zip::CompressionMethod) -> Vec<u8> {
        let mut zip = zip::ZipWriter::new(Cursor::new(Vec::new()));
        for (name, bytes) in members {
            zip.start_file(format!("{name}.npy"), SimpleFileOptions::default().compression_method(method)).unwrap();
            zip.write_all(bytes).unwrap();
        }
        zip.finish().unwrap().into_inner()
    }

    /// Five rows: an episode of two steps ending in a terminal, then one of three cut by a timeout.
    fn members() -> Vec<(&'static str, Vec<u8>)> {
        let obs = [0.0f32, 0.1, 1.0, 1.1, 2.0, 2.1, 3.0, 3.1, 4.0, 4.1];
        let next: Vec<f32> = obs.iter().map(|x| x + 0.5).collect();
        vec![
            ("observations", npy("<f4", &[5, 2], &f32s(&obs))),
            (
                "actions",
                npy(
                    "<f8",
                    &[5],
                    &[0.5f64, -0.5, 0.25, 0.0, 1.0].iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<_>>(),
                ),
            ),
            ("rewards", npy("<f4", &[5], &f32s(&[1.0, 2.0, 3.0, 4.0, 5.0]))),
            ("next_observations", npy("<f4", &[5, 2], &f32s(&next))),
            ("terminals", npy("|b1", &[5], &[0, 1, 0, 0, 0])),
            ("timeouts", npy("|u1", &[5], &[0, 0, 0, 0, 1])),
            ("infos/action_log_probs", npy("<f4", &[5], &f32s(&[-1.0, -1.5, -2.0, -0.5, -0.25]))),
        ]
    }

    #[test]
    fn reads_the_d4rl_layout_stored_or_compressed() {
        for method in [zip::CompressionMethod::Stored, zip::CompressionMethod::Deflated] {
            let d = read_npz(&archive(&members(), method), NpzLimits::default()).unwrap();
            assert_eq!((d.len(), d.observation_dim, d.action_dim), (5, 2, 1));
            assert_eq!(d.episode_offsets, vec![0, 2, 5]);
            assert_eq!(d.terminals, vec![false, true, false, false, false]);
            assert_eq!(d.truncations, vec![false, false, false, false, true]);
            assert_eq!(d.actions, vec![0.5, -0.5, 0.25, 0.0, 1.0]);
            assert_eq!(d.next_observation(4), &[4.5, 4.6]);
            assert_eq!(d.behavior_log_probs.as_deref(), Some(&[-1.0, -1.5, -2.0, -0.5, -0.25][..]));
        }
    }

    #[test]
    fn each_fault_is_named_with_the_array_or_the_row() {
        let read = |members: Vec<(&str, Vec<u8>)>| {
            read_npz(&archive(&members, zip::CompressionMethod::Stored), NpzLimits::default()).unwrap_err().to_string()
        };
        let without = |name: &str| members().into_iter().filter(|(n, _)| *n != name).collect::<Vec<_>>();
        let replaced = |name: &'static str, bytes: Vec<u8>| {
            members().into_iter().map(|(n, b)| if n == name { (n, bytes.clone()) } else { (n, b) }).collect::<Vec<_>>()
        };

        let missing = read(without("next_observations"));
        assert!(missing.starts_with("NPZ array `next_observations` is missing"), "{missing}");
        let short = read(replaced("rewards", npy("<f4", &[4], &f32s(&[1.0; 4]))));
        assert!(short.contains("`rewards` has 4 rows; observations has 5"), "{short}");
        let text = read(replaced("actions", npy("<U1", &[5], &[b'a', 0, 0, 0].repeat(5))));
        assert!(text.contains("`actions` has dtype '<U1'"), "{text}");
        let wide = read(replaced("next_observations", npy("<f4", &[5, 3], &f32s(&[0.0; 15]))));
        assert!(wide.contains("`next_observations` is 3 wide; observations is 2"), "{wide}");
        let cube = read(replaced("observations", npy("<f4", &[5, 1, 2], &f32s(&[0.0; 10]))));
        assert!(cube.contains("has shape [5, 1, 2]"), "{cube}");
        let garbled = read(replaced("rewards", b"not an array".to_vec()));
        assert!(garbled.contains("`rewards` not a .npy array"), "{garbled}");

        let nan = replaced("rewards", npy("<f4", &[5], &f32s(&[1.0, 2.0, f32::NAN, 4.0, 5.0])));
        let err = read_npz(&archive(&nan, zip::CompressionMethod::Stored), NpzLimits::default()).unwrap_err();
        assert!(matches!(err, IngestError::Dataset(DatasetError::NonFinite { .. })), "{err}");
        assert!(err.to_string().contains("step 2"), "{err}");

        let not_zip = read_npz(b"PK but not really", NpzLimits::default()).unwrap_err();
        assert!(matches!(not_zip, IngestError::NpzArchive { .. }), "{not_zip}");
        let tight = NpzLimits { max_array_bytes: 64, ..Default::default() };
        let big = read_npz(&archive(&members(), zip::CompressionMethod::Deflated), tight).unwrap_err().to_string();
        assert_eq!(big, "NPZ array `observations` is more than 64 bytes uncompressed");
        let few = NpzLimits { max_steps: 3, ..Default::default() };
        let many = read_npz(&archive(&members(), zip::CompressionMethod::Stored), few).unwrap_err();
        assert!(matches!(many, IngestError::Dataset(DatasetError::TooLarge { limit: 3 })), "{many}");
    }
}
