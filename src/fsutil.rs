//! Filesystem helpers: reads that refuse what is not a regular file ([`open_regular`]), atomic
//! writes, so that a crash never leaves a half-written output, and output sets staged in a
//! hidden folder and moved into place together ([`StagedDir`]).

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// What a file type is when it is not a regular file (`None` for a regular file).
pub fn non_regular_kind(file_type: &std::fs::FileType) -> Option<&'static str> {
    if file_type.is_file() {
        return None;
    }
    if file_type.is_dir() {
        return Some("a directory");
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if file_type.is_fifo() {
            return Some("a FIFO");
        }
        if file_type.is_socket() {
            return Some("a socket");
        }
        if file_type.is_char_device() || file_type.is_block_device() {
            return Some("a device");
        }
    }
    Some("something other than a file")
}

/// Opens `path` for reading when it is a regular file (or a link to one). Anything else (a
/// directory, a FIFO, a socket, a device) is an [`std::io::ErrorKind::InvalidInput`] error
/// that says what it is, so that a reader never blocks on a FIFO without a writer nor reads a
/// directory. On unix the file is opened non-blocking and checked with `fstat` (no race
/// between the check and the open); reads of a regular file are not affected by the flag.
pub fn open_regular(path: &Path) -> std::io::Result<std::fs::File> {
    let mut options = std::fs::OpenOptions::new();
    options.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.custom_flags(libc::O_NONBLOCK);
    }
    #[cfg(not(unix))]
    check_regular(&std::fs::metadata(path)?)?;
    let file = options.open(path)?;
    check_regular(&file.metadata()?)?;
    Ok(file)
}

fn check_regular(meta: &std::fs::Metadata) -> std::io::Result<()> {
    match non_regular_kind(&meta.file_type()) {
        None => Ok(()),
        Some(kind) => Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("expected a regular file, found {kind}"),
        )),
    }
}

/// Reads the whole regular file `path` (see [`open_regular`]).
pub fn read_regular(path: &Path) -> std::io::Result<Vec<u8>> {
    let mut file = open_regular(path)?;
    let mut bytes = Vec::new();
    file.read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// Reads the whole regular file `path` as UTF-8 text (see [`open_regular`]).
pub fn read_regular_to_string(path: &Path) -> std::io::Result<String> {
    let mut file = open_regular(path)?;
    let mut text = String::new();
    file.read_to_string(&mut text)?;
    Ok(text)
}

/// Writes a file atomically: the content goes to a temporary file beside `path`, is flushed and
/// synced, then renamed over `path`. Readers see either the old file or the whole new one.
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let file_name = path.file_name().map(|n| n.to_string_lossy().into_owned());
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        file_name.unwrap_or_else(|| "out".to_string()),
        std::process::id()
    ));
    let result = (|| {
        let file = std::fs::File::create(&tmp)?;
        let mut w = std::io::BufWriter::new(file);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        // Best effort: the temporary file is ours and useless after a failure.
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// A set of files written together: each goes into a fresh hidden folder inside the output
/// folder (`DIR/.densa-staging-PID-N`), and [`StagedDir::commit`] moves them into place, the
/// marker file (e.g. `summary.json`) removed first and moved in last. A reader that finds the
/// marker therefore finds beside it only files of the same set. The staging folder is removed
/// when the value is dropped, committed or not; the folders `create` made are removed too
/// when nothing was committed.
#[derive(Debug)]
pub struct StagedDir {
    dir: PathBuf,
    staging: PathBuf,
    /// The folders [`StagedDir::create`] made (`dir` and missing parents), deepest first:
    /// removed again, when still empty, if the set is never committed.
    created: Vec<PathBuf>,
    committed: bool,
}

/// Why an output folder cannot be used: `dir` exists as a file, lies under a file, or cannot
/// be created or written.
#[derive(Debug, thiserror::Error)]
#[error("output folder {}: {message}", dir.display())]
pub struct OutputDirError {
    /// The output folder.
    pub dir: PathBuf,
    /// What is wrong with it.
    pub message: String,
}

/// Creates the output folder `dir` (and its parents) when missing, with an error that names
/// the path when it exists as a file or lies under one, or cannot be created.
pub fn create_output_dir(dir: &Path) -> Result<(), OutputDirError> {
    let fail = |message: String| OutputDirError {
        dir: dir.to_path_buf(),
        message,
    };
    if dir.exists() && !dir.is_dir() {
        return Err(fail("exists and is not a folder".into()));
    }
    std::fs::create_dir_all(dir).map_err(|e| {
        // The first ancestor that exists but is not a folder, if any, explains ENOTDIR.
        let file = dir.ancestors().skip(1).find(|a| a.exists() && !a.is_dir());
        fail(match file {
            Some(f) => format!("cannot be created: {} is a file", f.display()),
            None => format!("cannot be created: {e}"),
        })
    })
}

impl StagedDir {
    /// Creates `dir` (and its parents) when missing and a fresh staging folder inside it, so
    /// that a folder that cannot hold the outputs is found before any work is done.
    pub fn create(dir: &Path) -> Result<Self, OutputDirError> {
        let fail = |message: String| OutputDirError {
            dir: dir.to_path_buf(),
            message,
        };
        let created: Vec<PathBuf> = dir
            .ancestors()
            .take_while(|a| !a.as_os_str().is_empty() && !a.exists())
            .map(Path::to_path_buf)
            .collect();
        create_output_dir(dir)?;
        static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let staging = dir.join(format!(".densa-staging-{}-{n}", std::process::id()));
        std::fs::create_dir(&staging).map_err(|e| fail(format!("not writable: {e}")))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            staging,
            created,
            committed: false,
        })
    }

    /// The output folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The staging folder the set's files are written into.
    pub fn path(&self) -> &Path {
        &self.staging
    }

    /// Moves `files` (names inside the staging folder) into `dest` (the output folder or a
    /// folder inside it, created when missing), then `marker` last; a `marker` already in
    /// `dest` is removed first.
    pub fn commit(mut self, dest: &Path, files: &[&str], marker: &str) -> std::io::Result<()> {
        self.committed = true;
        std::fs::create_dir_all(dest)?;
        match std::fs::remove_file(dest.join(marker)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
            _ => {}
        }
        for name in files.iter().chain([&marker]) {
            std::fs::rename(self.staging.join(name), dest.join(name))?;
        }
        Ok(())
    }
}

impl Drop for StagedDir {
    fn drop(&mut self) {
        // Best effort: after a commit the folder is empty, after a failure its files are useless.
        let _ = std::fs::remove_dir_all(&self.staging);
        if !self.committed {
            // A set never committed leaves no folder it made behind (`remove_dir` keeps any
            // that is not empty).
            for dir in &self.created {
                let _ = std::fs::remove_dir(dir);
            }
        }
    }
}
