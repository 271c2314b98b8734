//! Upload bytes kept on disk instead of in memory: an MCAP or NPZ upload (up to
//! `--max-upload-mib`, 2 GiB by default) is written to an unlinked temporary file as its
//! messages arrive, and decoded from a read-only map of that file, so that its size weighs on the
//! spill folder's disk and the page cache (which the kernel can evict), not on the process's heap.
//! Only the decoded columns, which are stored, are held in memory.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::ApiError;

/// An upload's file being received.
pub(crate) struct SpillFile {
    file: std::io::BufWriter<std::fs::File>,
    folder: PathBuf,
    len: usize,
}

/// Writes of the spill file are buffered to this size, so that most messages cost one copy.
const WRITE_BUFFER_BYTES: usize = 1 << 20;

impl SpillFile {
    /// A new empty spill file in `folder`; it has no name, so nothing is left behind however the
    /// process ends.
    pub(crate) fn create(folder: &Path) -> Result<SpillFile, ApiError> {
        let file = tempfile::tempfile_in(folder).map_err(|e| spill_error(folder, "create a file", e))?;
        Ok(SpillFile {
            file: std::io::BufWriter::with_capacity(WRITE_BUFFER_BYTES, file),
            folder: folder.to_path_buf(),
            len: 0,
        })
    }

    /// Appends `bytes`. A buffered write on the calling thread: at most one disk write per
    /// megabyte, as an upload message is up to `--max-message-mib` and arrives over the network.
    pub(crate) fn append(&mut self, bytes: &[u8]) -> Result<(), ApiError> {
        self.file.write_all(bytes).map_err(|e| spill_error(&self.folder, "write", e))?;
        self.len += bytes.len();
        Ok(())
    }

    /// Runs `decode` on the whole file's bytes (call it on the blocking pool: mapping is cheap,
    /// decoding is not).
    pub(crate) fn decode<T>(self, decode: impl FnOnce(&[u8]) -> Result<T, ApiError>) -> Result<T, ApiError> {
        let folder = self.folder.clone();
        let file = self.file.into_inner().map_err(|e| spill_error(&folder, "write", e.into_error()))?;
        if self.len == 0 {
            return decode(&[]);
        }
        // SAFETY: the map is only read, and the file is this process's alone: it was created
        // unlinked and no other handle to it exists, so nothing can truncate or change it while
        // the map lives.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| spill_error(&folder, "map", e))?;
        decode(&map)
    }
}

fn spill_error(folder: &Path, what: &str, source: std::io::Error) -> ApiError {
    ApiError::Spill { folder: folder.display().to_string(), what: what.to_string(), source }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn what_is_appended_is_decoded_whole_and_leaves_no_file() {
        let folder = tempfile::tempdir().unwrap();
        let mut spill = SpillFile::create(folder.path()).unwrap();
        let chunks: Vec<Vec<u8>> = (0..5u8).map(|i| vec![i; 700_000]).collect();
        for chunk in &chunks {
            spill.append(chunk).unwrap();
        }
        assert_eq!(std::fs::read_dir(folder.path()).unwrap().count(), 0, "the spill file has no name");
        let whole = spill.decode(|bytes| Ok(bytes.to_vec())).unwrap();
        assert_eq!(whole, chunks.concat());
        let empty = SpillFile::create(folder.path()).unwrap().decode(|bytes| Ok(bytes.len())).unwrap();
        assert_eq!(empty, 0);
    }

    #[test]
    fn a_missing_folder_is_named_in_the_error() {
        let Err(e) = SpillFile::create(Path::new("/nonexistent/spill")) else { panic!("created") };
        assert!(e.to_string().contains("/nonexistent/spill"), "{e}");
    }
}
