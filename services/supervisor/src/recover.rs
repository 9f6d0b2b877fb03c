//! `occ recover`: the readable part of an MCAP file that was cut short (a recorder killed
//! with SIGKILL, a full disk), written as a complete file that ordinary readers open.
//!
//! The cut file has no summary and no end magic. Every record before the cut is still
//! there: the recorder's chunks are written whole. This reads the file linearly, ignoring the
//! missing end, and copies the metadata and every message it reaches into a new file. It
//! stops at the first record it cannot read, and says where.

use std::fs::File;
use std::io::BufWriter;

use anyhow::Context as _;

use crate::cli::RecoverArgs;
use crate::output;

/// What was copied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Recovered {
    /// Messages copied.
    pub messages: u64,
    /// Metadata records copied.
    pub metadata: u64,
    /// Whether a damaged or cut record ended the copy before the file's end.
    pub cut: bool,
}

/// Copies what `input` holds, up to its first unreadable record, into `out`.
pub fn recover(input: &std::path::Path, out: &std::path::Path) -> anyhow::Result<Recovered> {
    let bytes = std::fs::read(input).with_context(|| format!("reading {}", input.display()))?;
    anyhow::ensure!(
        bytes.starts_with(mcap::MAGIC),
        "{}: not an MCAP file (no magic at the start)",
        input.display()
    );
    anyhow::ensure!(
        std::fs::canonicalize(input).ok() != std::fs::canonicalize(out).ok(),
        "--out {} is the input itself; write the recovered copy elsewhere",
        out.display()
    );
    let file = File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut writer = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .create(BufWriter::new(file))
        .with_context(|| format!("writing {}", out.display()))?;
    // Stream only up to the first record that cannot be read safely (where the file was
    // cut, or a damaged chunk): mcap's stream trusts a chunk's inner lengths.
    let (bytes, bad) = occ_log::scan::readable_part(&bytes);
    if let Some((at, reason)) = &bad {
        tracing::warn!("{}: copying up to byte {at}: {reason}", input.display());
    }
    let mut done = Recovered {
        cut: bad.is_some(),
        ..Recovered::default()
    };
    // metadata records sit between the chunks, at the top level
    let options = mcap::read::Options::IgnoreEndMagic.into();
    let metadata = occ_log::scan::no_panic(|| -> anyhow::Result<bool> {
        for record in mcap::read::LinearReader::new_with_options(bytes, options)? {
            match record {
                Ok(mcap::records::Record::Metadata(m)) => {
                    writer.write_metadata(&m)?;
                    done.metadata += 1;
                }
                Ok(_) => {}
                Err(_) => return Ok(true),
            }
        }
        Ok(false)
    });
    match metadata {
        Ok(Ok(cut)) => done.cut |= cut,
        Ok(Err(e)) => return Err(e.context(format!("recovering {}", input.display()))),
        Err(reason) => {
            tracing::warn!("{}: copy stopped: {reason}", input.display());
            done.cut = true;
        }
    }
    let stopped = occ_log::scan::for_each_message(bytes, |m| -> anyhow::Result<()> {
        writer.write(m)?;
        done.messages += 1;
        Ok(())
    })
    .with_context(|| format!("recovering {}", input.display()))?;
    if let Some(reason) = stopped {
        tracing::warn!("{}: copy stopped: {reason}", input.display());
        done.cut = true;
    }
    writer
        .finish()
        .with_context(|| format!("finishing {}", out.display()))?;
    Ok(done)
}

/// `occ recover IN.mcap --out OUT.mcap`.
pub fn run(args: &RecoverArgs) -> anyhow::Result<()> {
    let done = recover(&args.input, &args.out)?;
    output::line(&format!(
        "{}: {} messages and {} metadata records from {}{}",
        args.out.display(),
        done.messages,
        done.metadata,
        args.input.display(),
        if done.cut {
            " (it was cut short or damaged; everything before that is kept)"
        } else {
            " (it was whole)"
        }
    ));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use occ_log::{LogReader, LogTopics, LogWriter};

    #[test]
    fn a_cut_log_recovers_to_a_readable_file_with_the_sweeps_before_the_cut() {
        let dir = tempfile::tempdir().unwrap();
        let mut log =
            LogWriter::new(std::io::Cursor::new(Vec::new()), &LogTopics::default()).unwrap();
        let pose = occ_geom::pose_from_xyz_yaw(0.0, 0.0, 1.8, 0.0);
        for j in 0..40i64 {
            let t = 100_000_000 * j;
            log.write_transform(t, "world", "lidar", &pose).unwrap();
            let pts: Vec<[f32; 3]> = (0..20_000).map(|i| [i as f32 * 1e-3, 5.0, 0.5]).collect();
            log.write_points(t, "lidar", &pts, None).unwrap();
        }
        let whole = log.finish().unwrap().into_inner();
        let cut_path = dir.path().join("cut.mcap");
        std::fs::write(&cut_path, &whole[..whole.len() * 6 / 10]).unwrap();
        // the cut file is refused by the reader, the recovered one is not
        assert!(LogReader::open(&cut_path, &LogTopics::default()).is_err());
        let out = dir.path().join("recovered.mcap");
        let done = recover(&cut_path, &out).unwrap();
        assert!(done.cut, "{done:?}");
        let r = LogReader::open(&out, &LogTopics::default()).unwrap();
        let sweeps = r.sweeps().filter(|s| s.is_ok()).count();
        assert!(sweeps > 10 && sweeps < 40, "{sweeps} sweeps recovered");
        // a whole file copies whole
        let whole_path = dir.path().join("whole.mcap");
        std::fs::write(&whole_path, &whole).unwrap();
        let done = recover(&whole_path, &out).unwrap();
        assert!(!done.cut && done.messages == 80, "{done:?}");
        // not MCAP, and the input as output
        std::fs::write(&whole_path, b"not a log").unwrap();
        assert!(recover(&whole_path, &out).is_err());
        assert!(recover(&out, &out).is_err());
    }
}
