//! Little-endian encoding of dataset columns into chunk blobs.

use crate::StoreError;

/// The little-endian bytes of `values`; likewise for the other `encode_*`, booleans as one byte.
pub(crate) fn encode_f32(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

pub(crate) fn encode_f64(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

pub(crate) fn encode_bool(values: &[bool]) -> Vec<u8> {
    values.iter().map(|&b| u8::from(b)).collect()
}

pub(crate) fn encode_usize(values: &[usize]) -> Vec<u8> {
    values.iter().flat_map(|&v| (v as u64).to_le_bytes()).collect()
}

/// Each string as a `u32` little-endian byte length followed by its UTF-8 bytes.
pub(crate) fn encode_str(values: &[String]) -> Vec<u8> {
    let mut out = Vec::with_capacity(values.iter().map(|s| 4 + s.len()).sum());
    for s in values {
        out.extend_from_slice(&(s.len() as u32).to_le_bytes());
        out.extend_from_slice(s.as_bytes());
    }
    out
}

fn fixed<'a, const N: usize>(blob: &'a [u8], column: &str) -> Result<impl Iterator<Item = [u8; N]> + 'a, StoreError> {
    if blob.len() % N != 0 {
        return Err(StoreError::Corrupt(format!(
            "chunk of column {column} has {} bytes, not a multiple of {N}",
            blob.len()
        )));
    }
    Ok(blob.chunks_exact(N).map(|c| c.try_into().expect("chunks_exact yields N bytes")))
}

pub(crate) fn decode_f32(dst: &mut Vec<f32>, blob: &[u8], column: &str) -> Result<(), StoreError> {
    dst.extend(fixed::<4>(blob, column)?.map(f32::from_le_bytes));
    Ok(())
}

pub(crate) fn decode_f64(dst: &mut Vec<f64>, blob: &[u8], column: &str) -> Result<(), StoreError> {
    dst.extend(fixed::<8>(blob, column)?.map(f64::from_le_bytes));
    Ok(())
}

pub(crate) fn decode_bool(dst: &mut Vec<bool>, blob: &[u8], column: &str) -> Result<(), StoreError> {
    for &b in blob {
        match b {
            0 => dst.push(false),
            1 => dst.push(true),
            other => return Err(StoreError::Corrupt(format!("column {column} holds the byte {other}, not a bool"))),
        }
    }
    Ok(())
}

pub(crate) fn decode_usize(dst: &mut Vec<usize>, blob: &[u8], column: &str) -> Result<(), StoreError> {
    for bytes in fixed::<8>(blob, column)? {
        let v = u64::from_le_bytes(bytes);
        dst.push(usize::try_from(v).map_err(|_| StoreError::Corrupt(format!("column {column} holds {v}")))?);
    }
    Ok(())
}

pub(crate) fn decode_str(dst: &mut Vec<String>, mut blob: &[u8], column: &str) -> Result<(), StoreError> {
    let corrupt = || StoreError::Corrupt(format!("chunk of column {column} is truncated or not UTF-8"));
    while !blob.is_empty() {
        let (len, rest) = blob.split_first_chunk::<4>().ok_or_else(corrupt)?;
        let len = u32::from_le_bytes(*len) as usize;
        if rest.len() < len {
            return Err(corrupt());
        }
        let (s, rest) = rest.split_at(len);
        dst.push(String::from_utf8(s.to_vec()).map_err(|_| corrupt())?);
        blob = rest;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_are_bit_exact() {
        let f = [f32::MAX, f32::MIN, f32::MIN_POSITIVE, -0.0, 1e-45, f32::INFINITY];
        let mut back = Vec::new();
        decode_f32(&mut back, &encode_f32(&f), "f").unwrap();
        assert_eq!(
            back.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            f.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );

        let d = [f64::MAX, -f64::MIN_POSITIVE, -0.0, 5e-324];
        let mut back = Vec::new();
        decode_f64(&mut back, &encode_f64(&d), "d").unwrap();
        assert_eq!(
            back.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            d.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );

        let s = vec![String::new(), "épisode-1".to_owned(), "x".repeat(300)];
        let mut back = Vec::new();
        decode_str(&mut back, &encode_str(&s), "s").unwrap();
        assert_eq!(back, s);

        let mut back = Vec::new();
        decode_usize(&mut back, &encode_usize(&[0, 3, usize::MAX]), "u").unwrap();
        assert_eq!(back, vec![0, 3, usize::MAX]);
    }

    #[test]
    fn malformed_blobs_are_corrupt() {
        assert!(matches!(decode_f32(&mut Vec::new(), &[0, 0, 0], "f"), Err(StoreError::Corrupt(_))));
        assert!(matches!(decode_bool(&mut Vec::new(), &[2], "b"), Err(StoreError::Corrupt(_))));
        assert!(matches!(decode_str(&mut Vec::new(), &[5, 0, 0, 0, b'a'], "s"), Err(StoreError::Corrupt(_))));
        assert!(matches!(decode_str(&mut Vec::new(), &[1, 0, 0, 0, 0xff], "s"), Err(StoreError::Corrupt(_))));
    }
}
