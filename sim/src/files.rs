//! Reading files a user names (scenario files, weight files) with a size
//! limit, so that a wrong path (`/dev/zero`, a disk image) fails with a
//! clear error instead of growing the process until it is killed.

use std::io::Read;
use std::path::Path;

/// Reads `path` whole if it holds at most `limit` bytes; a longer file (or
/// an endless one) is an `InvalidData` error naming the limit.
pub fn read_bounded(path: &Path, limit: u64) -> std::io::Result<Vec<u8>> {
    let file = std::fs::File::open(path)?;
    let mut bytes = Vec::new();
    file.take(limit + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > limit {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("larger than the {} MiB such a file may be", limit >> 20),
        ));
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_up_to_the_limit_read_and_endless_ones_fail() {
        let dir = std::env::temp_dir().join(format!("v2x-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("a");
        std::fs::write(&f, vec![7u8; 3 << 20]).unwrap();
        assert_eq!(read_bounded(&f, 3 << 20).unwrap().len(), 3 << 20);
        let err = read_bounded(&f, 2 << 20).unwrap_err();
        assert_eq!(err.to_string(), "larger than the 2 MiB such a file may be");
        // An endless file stops at the limit.
        if Path::new("/dev/zero").exists() {
            assert!(read_bounded(Path::new("/dev/zero"), 1 << 20).is_err());
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
