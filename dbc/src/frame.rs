//! The one frame type every tankbench node, transport and recorder shares.
//!
//! Classic CAN only (8 data bytes at most). CAN FD frames are refused at the transport
//! boundary with a clear error rather than truncated.

/// A classic CAN 2.0 frame, independent of any I/O library.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct CanFrame {
    /// 11-bit (standard) or 29-bit (extended) identifier, without flag bits.
    pub id: u32,
    /// True for a 29-bit identifier.
    pub extended: bool,
    /// Remote transmission request.
    pub rtr: bool,
    /// Error frame (the kernel's CAN_ERR_FLAG); `id` then holds the error class bits.
    pub error: bool,
    /// Data length code, 0..=8.
    pub dlc: u8,
    /// Payload; bytes past `dlc` are zero.
    pub data: [u8; 8],
}

impl CanFrame {
    /// A standard-ID data frame. `data` longer than 8 bytes is a programming error and is cut
    /// at 8 (callers that take untrusted lengths use [`CanFrame::try_new`]).
    pub fn new(id: u32, data: &[u8]) -> Self {
        let n = data.len().min(8);
        let mut buf = [0u8; 8];
        buf[..n].copy_from_slice(&data[..n]);
        CanFrame {
            id,
            extended: id > 0x7FF,
            rtr: false,
            error: false,
            dlc: n as u8,
            data: buf,
        }
    }

    /// A data frame from untrusted input: refuses more than 8 bytes and out-of-range IDs.
    pub fn try_new(id: u32, extended: bool, data: &[u8]) -> Result<Self, FrameError> {
        if data.len() > 8 {
            return Err(FrameError::TooLong {
                id,
                len: data.len(),
            });
        }
        let max = if extended { 0x1FFF_FFFF } else { 0x7FF };
        if id > max {
            return Err(FrameError::BadId { id, extended });
        }
        let mut f = CanFrame::new(id, data);
        f.extended = extended;
        Ok(f)
    }

    /// The payload bytes actually carried (`dlc` of them).
    pub fn payload(&self) -> &[u8] {
        &self.data[..(self.dlc as usize).min(8)]
    }
}

/// A frame with the time it crossed the bus, in nanoseconds (simulated time in lockstep,
/// the kernel receive timestamp on SocketCAN).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TimedFrame {
    pub t_ns: u64,
    pub frame: CanFrame,
}

/// Why a frame could not be built from untrusted input.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum FrameError {
    #[error(
        "frame 0x{id:X}: {len} data bytes, classic CAN carries at most 8 (CAN FD is not supported)"
    )]
    TooLong { id: u32, len: usize },
    #[error("frame id 0x{id:X} does not fit a {} identifier", if *extended { "29-bit" } else { "11-bit" })]
    BadId { id: u32, extended: bool },
}

/// A sans-IO bus participant: plain deterministic code, time passed in, no clocks, no I/O.
///
/// The same node runs lockstep in one process (the bench's in-memory bus calls it), as its
/// own process over SocketCAN (a thin tokio shell calls it), and offline over a recording.
pub trait Node {
    /// Deliver a frame that crossed the bus at `now_ns`. Frames the node sends in reaction
    /// are pushed to `tx`.
    fn on_frame(&mut self, now_ns: u64, frame: &CanFrame, tx: &mut Vec<CanFrame>);
    /// Run the node's timers up to `now_ns`; frames due are pushed to `tx`.
    fn poll(&mut self, now_ns: u64, tx: &mut Vec<CanFrame>);
    /// The next time at which `poll` has work to do.
    fn next_wakeup_ns(&self) -> u64;
}
