//! The bridge between a worker's trainer (the forecaster stage, a process of the worker's
//! graph) and the worker's [`Collective`](crate::Collective), which lives in `occ train`
//! for the whole job while graphs come and go (one per log).
//!
//! A Unix socket, one connection per graph run. On connect the bridge sends [`HELLO`], the
//! world size and the rank (u64 each). Then each request is a frame of `f32` values and
//! each answer the summed frame, or an error frame. Frames are little-endian: a u64 count
//! and the values; an error frame is the count [`ERROR_FRAME`], a u64 byte length and the
//! message in UTF-8.

use std::io::{Read, Write};

/// The first bytes the bridge sends on a connection.
pub const HELLO: &[u8; 12] = b"occ-reduce/1";
/// The count that marks an error frame.
pub const ERROR_FRAME: u64 = u64::MAX;
/// The largest frame either end accepts (values): 1 G values, 4 GiB.
pub const MAX_VALUES: u64 = 1 << 30;

/// Writes a frame of values.
///
/// # Errors
/// The socket's error.
pub fn write_values(w: &mut impl Write, values: &[f32]) -> std::io::Result<()> {
    let mut out = Vec::with_capacity(8 + 4 * values.len());
    out.extend_from_slice(&(values.len() as u64).to_le_bytes());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    w.write_all(&out)?;
    w.flush()
}

/// Writes an error frame.
///
/// # Errors
/// The socket's error.
pub fn write_error(w: &mut impl Write, message: &str) -> std::io::Result<()> {
    w.write_all(&ERROR_FRAME.to_le_bytes())?;
    w.write_all(&(message.len() as u64).to_le_bytes())?;
    w.write_all(message.as_bytes())?;
    w.flush()
}

/// A frame read: values, or the peer's error message.
#[derive(Debug, Clone, PartialEq)]
pub enum Frame {
    /// A frame of values.
    Values(Vec<f32>),
    /// An error frame's message.
    Error(String),
}

fn read_u64(r: &mut impl Read) -> std::io::Result<u64> {
    let mut b = [0u8; 8];
    r.read_exact(&mut b)?;
    Ok(u64::from_le_bytes(b))
}

/// Reads one frame.
///
/// # Errors
/// The socket's error (`UnexpectedEof` when the peer closed), or `InvalidData` for a frame
/// above [`MAX_VALUES`].
pub fn read_frame(r: &mut impl Read) -> std::io::Result<Frame> {
    let n = read_u64(r)?;
    if n == ERROR_FRAME {
        let len = read_u64(r)?.min(1 << 20);
        let mut text = vec![0u8; usize::try_from(len).unwrap_or(0)];
        r.read_exact(&mut text)?;
        return Ok(Frame::Error(String::from_utf8_lossy(&text).into_owned()));
    }
    if n > MAX_VALUES {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("a frame of {n} values (at most {MAX_VALUES})"),
        ));
    }
    let mut bytes = vec![0u8; usize::try_from(n * 4).unwrap_or(0)];
    r.read_exact(&mut bytes)?;
    Ok(Frame::Values(
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
    ))
}

/// Writes the bridge's greeting: [`HELLO`], world, rank.
///
/// # Errors
/// The socket's error.
pub fn write_hello(w: &mut impl Write, world: u32, rank: u32) -> std::io::Result<()> {
    w.write_all(HELLO)?;
    w.write_all(&u64::from(world).to_le_bytes())?;
    w.write_all(&u64::from(rank).to_le_bytes())?;
    w.flush()
}

/// Reads the bridge's greeting: (world, rank).
///
/// # Errors
/// The socket's error, or `InvalidData` if it is not an occ bridge.
pub fn read_hello(r: &mut impl Read) -> std::io::Result<(u32, u32)> {
    let mut magic = [0u8; 12];
    r.read_exact(&mut magic)?;
    if &magic != HELLO {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            "not an occ all-reduce bridge",
        ));
    }
    let world = u32::try_from(read_u64(r)?).unwrap_or(u32::MAX);
    let rank = u32::try_from(read_u64(r)?).unwrap_or(u32::MAX);
    Ok((world, rank))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_errors_carry_their_message() {
        let mut buf = Vec::new();
        write_hello(&mut buf, 4, 2).unwrap();
        write_values(&mut buf, &[1.0, -2.5, f32::MAX]).unwrap();
        write_error(&mut buf, "rank 1 died").unwrap();
        let mut r = buf.as_slice();
        assert_eq!(read_hello(&mut r).unwrap(), (4, 2));
        assert_eq!(
            read_frame(&mut r).unwrap(),
            Frame::Values(vec![1.0, -2.5, f32::MAX])
        );
        assert_eq!(
            read_frame(&mut r).unwrap(),
            Frame::Error("rank 1 died".into())
        );
        assert_eq!(
            read_frame(&mut r).unwrap_err().kind(),
            std::io::ErrorKind::UnexpectedEof
        );
    }

    #[test]
    fn an_oversized_or_foreign_frame_is_refused() {
        let huge = (MAX_VALUES + 1).to_le_bytes();
        assert_eq!(
            read_frame(&mut huge.as_slice()).unwrap_err().kind(),
            std::io::ErrorKind::InvalidData
        );
        let foreign = [0u8; 28];
        assert_eq!(
            read_hello(&mut foreign.as_slice()).unwrap_err().kind(),
            std::io::ErrorKind::InvalidData
        );
    }
}
