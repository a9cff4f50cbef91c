//! SocketCAN ([`CanBus`], socketcan 4 + tokio): the transport of the nodes' processes and of
//! the bench's recorder.
//!
//! [`CanBus`] opens and configures the socket with socketcan 4 (bind, error filter, loopback
//! on, own messages off) but receives with its own `recvmsg` inside tokio's `AsyncFd`
//! readiness: socketcan's `read_frame_with_timestamp` does return the kernel `SO_TIMESTAMPNS`
//! stamp, but it reports a CAN FD frame only as a bare `InvalidData`, and its frame types would
//! be converted again on every frame. Receiving the raw `canfd_frame` ourselves keeps the
//! receive path allocation-free and lets a CAN FD frame (tankbench's frame type is classic CAN)
//! be skipped by name: [`CanBus::recv`] counts it, logs a warning naming its ID once per ID,
//! and goes on with the next frame.

use std::collections::BTreeSet;
use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::sync::Mutex;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use socketcan::{Socket as _, SocketOptions as _};
use tokio::io::Interest;
use tokio::io::unix::AsyncFd;

use tankbench_dbc::{CanFrame, TimedFrame};

// ---------------------------------------------------------------------------------------------
// SocketCAN
// ---------------------------------------------------------------------------------------------

/// Why a SocketCAN operation failed. Every message names the interface.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// The interface could not be opened (no CAN in the kernel, no such interface, ...).
    #[error("{}", open_message(.iface, .source))]
    Open { iface: String, source: io::Error },
    /// The interface went down or was removed while in use.
    #[error(
        "SocketCAN interface {iface:?} went away: {source}. Bring it back up (ip link set up {iface}) and restart"
    )]
    BusGone { iface: String, source: io::Error },
    /// A frame that cannot be sent (error frame, DLC > 8, ID out of range).
    #[error("cannot send frame 0x{id:X} on {iface:?}: {why}")]
    BadFrame {
        iface: String,
        id: u32,
        why: &'static str,
    },
    /// [`CanBus::open`] was called outside a tokio runtime.
    #[error("CanBus::open({iface:?}) must be called from within a tokio runtime")]
    NoRuntime { iface: String },
    /// Any other socket error.
    #[error("SocketCAN {op} on {iface:?} failed: {source}")]
    Io {
        iface: String,
        op: &'static str,
        source: io::Error,
    },
}

fn open_message(iface: &str, source: &io::Error) -> String {
    match source.raw_os_error() {
        Some(libc::EAFNOSUPPORT) | Some(libc::EPROTONOSUPPORT) => format!(
            "cannot open SocketCAN interface {iface:?}: {source}. This kernel has no CAN support (CONFIG_CAN unset): \
             run the lockstep mode (omit --iface), or run the vcan tests with tests/vcan/run, which boots a guest \
             kernel that has vcan."
        ),
        Some(libc::ENODEV) => format!(
            "no such CAN interface {iface:?} ({source}): create it with: ip link add dev {iface} type vcan && \
             ip link set up {iface} (or run the lockstep mode: omit --iface)"
        ),
        Some(libc::EPERM) | Some(libc::EACCES) => {
            format!(
                "cannot open SocketCAN interface {iface:?}: {source}: raw CAN sockets need permission here"
            )
        }
        _ => format!("cannot open SocketCAN interface {iface:?}: {source}"),
    }
}

/// Size of `struct can_frame`.
const CAN_MTU: usize = 16;
/// Size of `struct canfd_frame`.
const CANFD_MTU: usize = 72;
/// Receive buffer asked for (best effort: the kernel caps it at `net.core.rmem_max` unless
/// the process has CAP_NET_ADMIN).
const RCVBUF_BYTES: libc::c_int = 4 << 20;

/// Layout of `struct canfd_frame`; a classic `struct can_frame` is its 16-byte prefix.
#[repr(C, align(8))]
#[derive(Clone, Copy)]
struct RawFrame {
    can_id: u32,
    len: u8,
    flags: u8,
    res0: u8,
    len8_dlc: u8,
    data: [u8; 64],
}

impl RawFrame {
    const ZERO: RawFrame = RawFrame {
        can_id: 0,
        len: 0,
        flags: 0,
        res0: 0,
        len8_dlc: 0,
        data: [0; 64],
    };
}

/// A SocketCAN interface (classic CAN) for the per-process mode of the nodes and the bench.
pub struct CanBus {
    fd: AsyncFd<socketcan::CanSocket>,
    iface: String,
    /// CAN FD frames skipped so far, and the IDs already warned about.
    fd_skipped: Mutex<(u64, BTreeSet<u32>)>,
}

impl std::fmt::Debug for CanBus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CanBus")
            .field("iface", &self.iface)
            .field("fd", &self.fd.as_raw_fd())
            .finish()
    }
}

impl CanBus {
    /// Opens `iface`: every frame is received, error frames too. Enables kernel receive timestamps (SO_TIMESTAMPNS), asks for a 4 MiB receive
    /// buffer, keeps loopback on (other local processes see our frames) and our own frames
    /// off. Must be called within a tokio runtime.
    pub fn open(iface: &str) -> Result<CanBus, TransportError> {
        let open_err = |source: io::Error| TransportError::Open {
            iface: iface.to_string(),
            source,
        };
        if tokio::runtime::Handle::try_current().is_err() {
            return Err(TransportError::NoRuntime {
                iface: iface.to_string(),
            });
        }
        // Probe AF_CAN first so that a kernel without CAN says so, rather than "no such
        // device" from the interface-name lookup socketcan does first.
        // SAFETY: plain socket(2) call; the fd is owned (and closed) by OwnedFd.
        let probe = unsafe {
            libc::socket(
                libc::AF_CAN,
                libc::SOCK_RAW | libc::SOCK_CLOEXEC,
                libc::CAN_RAW,
            )
        };
        if probe < 0 {
            return Err(open_err(io::Error::last_os_error()));
        }
        // SAFETY: `probe` is a fresh, valid fd that nothing else owns.
        drop(unsafe { OwnedFd::from_raw_fd(probe) });

        let sock = socketcan::CanSocket::open(iface).map_err(open_err)?;
        let io_err = |op: &'static str| {
            move |source: io::Error| TransportError::Io {
                iface: iface.to_string(),
                op,
                source,
            }
        };
        sock.set_error_filter_accept_all()
            .map_err(io_err("set error filter"))?;
        sock.set_loopback(true).map_err(io_err("enable loopback"))?;
        sock.set_recv_own_msgs(false)
            .map_err(io_err("disable own messages"))?;
        sock.set_recv_timestamp(true)
            .map_err(io_err("enable SO_TIMESTAMPNS"))?;
        let fd = sock.as_raw_fd();
        // CAN FD frames are let through so they can be skipped by name instead of vanishing
        // silently; best effort (old kernels lack the option).
        if let Err(e) = setsockopt_int(fd, libc::SOL_CAN_RAW, libc::CAN_RAW_FD_FRAMES, 1) {
            tracing::debug!(iface, error = %e, "CAN_RAW_FD_FRAMES not available");
        }
        if setsockopt_int(fd, libc::SOL_SOCKET, libc::SO_RCVBUFFORCE, RCVBUF_BYTES).is_err()
            && let Err(e) = setsockopt_int(fd, libc::SOL_SOCKET, libc::SO_RCVBUF, RCVBUF_BYTES)
        {
            tracing::debug!(iface, error = %e, "could not enlarge the receive buffer");
        }
        sock.set_nonblocking(true)
            .map_err(io_err("set non-blocking"))?;
        // SAFETY: the fd is owned by `sock` (a socket2::Socket inside), which the AsyncFd
        // takes ownership of; it stays open and unchanged until the AsyncFd is dropped.
        let fd = unsafe { AsyncFd::register(sock) }
            .map_err(|e| io_err("register with tokio")(e.into_parts().1))?;
        Ok(CanBus {
            fd,
            iface: iface.to_string(),
            fd_skipped: Mutex::new((0, BTreeSet::new())),
        })
    }

    /// The interface name.
    pub fn iface(&self) -> &str {
        &self.iface
    }

    fn map_err(&self, op: &'static str, source: io::Error) -> TransportError {
        match source.raw_os_error() {
            Some(libc::ENETDOWN) | Some(libc::ENODEV) | Some(libc::ENXIO) => {
                TransportError::BusGone {
                    iface: self.iface.clone(),
                    source,
                }
            }
            _ => TransportError::Io {
                iface: self.iface.clone(),
                op,
                source,
            },
        }
    }

    /// Receives the next frame (data, RTR or error frame) with its kernel receive timestamp
    /// (SO_TIMESTAMPNS, ns since the UNIX epoch; the host clock is used only if the kernel
    /// attached none). CAN FD frames are skipped: counted ([`CanBus::can_fd_skipped`]) and
    /// logged as a warning naming the ID, once per ID.
    pub async fn recv(&self) -> Result<TimedFrame, TransportError> {
        loop {
            let mut guard = self
                .fd
                .readable()
                .await
                .map_err(|e| self.map_err("poll", e))?;
            match guard.try_io(|inner| recv_raw(inner.as_raw_fd())) {
                Ok(Ok(Received::Classic(tf))) => return Ok(tf),
                Ok(Ok(Received::Fd { id, len })) => self.skip_fd(id, len),
                Ok(Ok(Received::Short(n))) => {
                    return Err(TransportError::Io {
                        iface: self.iface.clone(),
                        op: "recv",
                        source: io::Error::new(
                            io::ErrorKind::InvalidData,
                            format!("short CAN frame of {n} bytes"),
                        ),
                    });
                }
                Ok(Err(e)) => return Err(self.map_err("recv", e)),
                Err(_would_block) => continue,
            }
        }
    }

    fn skip_fd(&self, id: u32, len: u8) {
        let mut g = self.fd_skipped.lock().unwrap_or_else(|p| p.into_inner());
        g.0 += 1;
        if g.1.insert(id) {
            tracing::warn!(
                iface = %self.iface,
                "CAN FD frame 0x{id:X} ({len} bytes) skipped: tankbench's transport is classic CAN only"
            );
        }
    }

    /// CAN FD frames received and skipped so far.
    pub fn can_fd_skipped(&self) -> u64 {
        self.fd_skipped
            .lock()
            .map_or_else(|p| p.into_inner().0, |g| g.0)
    }

    /// Sends a data or RTR frame. Error frames, DLC > 8 and out-of-range IDs are refused. A
    /// full transmit queue (ENOBUFS) is retried for up to 100 ms.
    pub async fn send(&self, frame: &CanFrame) -> Result<(), TransportError> {
        let bad = |why| TransportError::BadFrame {
            iface: self.iface.clone(),
            id: frame.id,
            why,
        };
        if frame.error {
            return Err(bad("error frames cannot be sent"));
        }
        if frame.dlc > 8 {
            return Err(bad("DLC above 8 (CAN FD is not supported)"));
        }
        let max = if frame.extended {
            libc::CAN_EFF_MASK
        } else {
            libc::CAN_SFF_MASK
        };
        if frame.id > max {
            return Err(bad("identifier does not fit its 11/29-bit format"));
        }
        let mut raw = RawFrame::ZERO;
        raw.can_id = frame.id
            | if frame.extended {
                libc::CAN_EFF_FLAG
            } else {
                0
            }
            | if frame.rtr { libc::CAN_RTR_FLAG } else { 0 };
        raw.len = frame.dlc;
        let n = frame.dlc as usize;
        if !frame.rtr {
            raw.data[..n].copy_from_slice(&frame.data[..n]);
        }
        let mut retries = 0u32;
        loop {
            let r = self
                .fd
                .async_io(Interest::WRITABLE, |inner| {
                    write_raw(inner.as_raw_fd(), &raw)
                })
                .await;
            match r {
                Ok(()) => return Ok(()),
                Err(e) if e.raw_os_error() == Some(libc::ENOBUFS) && retries < 100 => {
                    retries += 1;
                    tokio::time::sleep(Duration::from_millis(1)).await;
                }
                Err(e) => return Err(self.map_err("send", e)),
            }
        }
    }
}

fn setsockopt_int(
    fd: RawFd,
    level: libc::c_int,
    name: libc::c_int,
    value: libc::c_int,
) -> io::Result<()> {
    // SAFETY: `value` outlives the call and its size is passed.
    let r = unsafe {
        libc::setsockopt(
            fd,
            level,
            name,
            (&value as *const libc::c_int).cast(),
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        )
    };
    if r < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(())
    }
}

enum Received {
    Classic(TimedFrame),
    Fd { id: u32, len: u8 },
    Short(usize),
}

/// Converts a kernel `can_id` word and payload into a [`CanFrame`].
fn frame_from_raw(raw: &RawFrame) -> CanFrame {
    let w = raw.can_id;
    let error = w & libc::CAN_ERR_FLAG != 0;
    let extended = !error && w & libc::CAN_EFF_FLAG != 0;
    let rtr = !error && w & libc::CAN_RTR_FLAG != 0;
    let id = if error {
        w & libc::CAN_ERR_MASK
    } else if extended {
        w & libc::CAN_EFF_MASK
    } else {
        w & libc::CAN_SFF_MASK
    };
    let dlc = raw.len.min(8);
    let mut data = [0u8; 8];
    if !rtr {
        data[..dlc as usize].copy_from_slice(&raw.data[..dlc as usize]);
    }
    CanFrame {
        id,
        extended,
        rtr,
        error,
        dlc,
        data,
    }
}

/// One `recvmsg` with an SO_TIMESTAMPNS control message.
fn recv_raw(fd: RawFd) -> io::Result<Received> {
    let mut raw = RawFrame::ZERO;
    let mut iov = libc::iovec {
        iov_base: (&mut raw as *mut RawFrame).cast(),
        iov_len: CANFD_MTU,
    };
    // Room for one timespec cmsg (and a spare), 8-byte aligned as cmsghdr requires.
    let mut ctrl = [0u64; 16];
    // SAFETY: msghdr is plain data; all-zero is a valid initial value.
    let mut msg: libc::msghdr = unsafe { std::mem::zeroed() };
    msg.msg_iov = &mut iov;
    msg.msg_iovlen = 1;
    msg.msg_control = ctrl.as_mut_ptr().cast();
    msg.msg_controllen = std::mem::size_of_val(&ctrl) as _;
    // SAFETY: iov points at `raw` (CANFD_MTU bytes), control at `ctrl`; both outlive the call.
    let n = unsafe { libc::recvmsg(fd, &mut msg, 0) };
    if n < 0 {
        return Err(io::Error::last_os_error());
    }
    let n = n as usize;
    let mut t_ns: Option<u64> = None;
    // SAFETY: the CMSG_* macros walk the control buffer the kernel filled, bounded by
    // msg_controllen; the payload is read unaligned.
    unsafe {
        let mut cmsg = libc::CMSG_FIRSTHDR(&msg);
        while !cmsg.is_null() {
            if (*cmsg).cmsg_level == libc::SOL_SOCKET
                && (*cmsg).cmsg_type == libc::SO_TIMESTAMPNS
                && (*cmsg).cmsg_len as usize
                    >= libc::CMSG_LEN(std::mem::size_of::<libc::timespec>() as u32) as usize
            {
                let ts: libc::timespec = std::ptr::read_unaligned(libc::CMSG_DATA(cmsg).cast());
                t_ns = Some(
                    (ts.tv_sec as u64)
                        .saturating_mul(1_000_000_000)
                        .saturating_add(ts.tv_nsec as u64),
                );
            }
            cmsg = libc::CMSG_NXTHDR(&msg, cmsg);
        }
    }
    match n {
        CAN_MTU => {
            let t_ns = t_ns.unwrap_or_else(now_ns);
            Ok(Received::Classic(TimedFrame {
                t_ns,
                frame: frame_from_raw(&raw),
            }))
        }
        CANFD_MTU => Ok(Received::Fd {
            id: raw.can_id & libc::CAN_EFF_MASK,
            len: raw.len,
        }),
        other => Ok(Received::Short(other)),
    }
}

fn write_raw(fd: RawFd, raw: &RawFrame) -> io::Result<()> {
    // SAFETY: writes the first CAN_MTU bytes of `raw`, a fully initialised repr(C) value.
    let n = unsafe { libc::write(fd, (raw as *const RawFrame).cast(), CAN_MTU) };
    if n < 0 {
        Err(io::Error::last_os_error())
    } else if n as usize != CAN_MTU {
        Err(io::Error::new(
            io::ErrorKind::WriteZero,
            format!("short CAN write of {n} bytes"),
        ))
    } else {
        Ok(())
    }
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_frames_convert_with_flags_and_zeroed_tail() {
        let mut raw = RawFrame::ZERO;
        raw.can_id = 0x1ABC_DEF0 | libc::CAN_EFF_FLAG;
        raw.len = 3;
        raw.data[..8].copy_from_slice(&[1, 2, 3, 4, 5, 6, 7, 8]);
        let f = frame_from_raw(&raw);
        assert_eq!(
            (f.id, f.extended, f.rtr, f.error, f.dlc),
            (0x1ABC_DEF0, true, false, false, 3)
        );
        assert_eq!(f.data, [1, 2, 3, 0, 0, 0, 0, 0]);
        raw.can_id = 0x20 | libc::CAN_ERR_FLAG;
        raw.len = 8;
        let f = frame_from_raw(&raw);
        assert_eq!((f.id, f.error, f.extended), (0x20, true, false));
        raw.can_id = 0x123 | libc::CAN_RTR_FLAG;
        raw.len = 2;
        let f = frame_from_raw(&raw);
        assert_eq!((f.id, f.rtr, f.dlc, f.data), (0x123, true, 2, [0; 8]));
    }

    #[tokio::test]
    async fn opening_a_missing_interface_names_it_and_the_os_error() {
        let e = CanBus::open("tbnope0").unwrap_err();
        let msg = e.to_string();
        println!("{msg}");
        assert!(
            matches!(&e, TransportError::Open { iface, .. } if iface == "tbnope0"),
            "{msg}"
        );
        assert!(
            msg.contains("\"tbnope0\"") && msg.contains("os error"),
            "{msg}"
        );
        let code = match &e {
            TransportError::Open { source, .. } => source.raw_os_error(),
            _ => None,
        };
        assert!(
            matches!(code, Some(97) | Some(19)),
            "expected EAFNOSUPPORT or ENODEV: {msg}"
        );
        if code == Some(97) {
            assert!(
                msg.contains("no CAN support") && msg.contains("tests/vcan/run"),
                "{msg}"
            );
        } else {
            assert!(msg.contains("ip link add dev tbnope0 type vcan"), "{msg}");
        }
    }

    #[test]
    fn opening_outside_a_tokio_runtime_is_an_error_not_a_panic() {
        let e = CanBus::open("vcan0").unwrap_err();
        assert!(matches!(e, TransportError::NoRuntime { .. }), "{e}");
        assert!(e.to_string().contains("vcan0"));
    }
}

/// Tests on a real vcan0, built with the `vcan` feature (tests/vcan/run-tests runs them in a
/// guest whose kernel has vcan) and ignored otherwise.
#[cfg(test)]
mod tests_vcan {
    use super::*;
    use tokio::time::timeout;

    const IFACE: &str = "vcan0";

    fn open() -> CanBus {
        CanBus::open(IFACE).unwrap_or_else(|e| panic!("{e}"))
    }

    #[tokio::test]
    #[cfg_attr(
        not(feature = "vcan"),
        ignore = "needs vcan0: run tests/vcan/run-tests"
    )]
    async fn vcan_round_trip_between_two_sockets_with_kernel_timestamp() {
        let a = open();
        let b = open();
        let sent = tankbench_dbc::msg::PlantLevels {
            h1_cm: 30.12,
            h2_cm: 15.07,
            level_seq: 17,
            level_status: 0,
            level_crc: 0,
        }
        .encode();
        a.send(&sent).await.unwrap_or_else(|e| panic!("{e}"));
        let got = timeout(Duration::from_secs(1), b.recv()).await;
        let got = got
            .unwrap_or_else(|_| panic!("no frame within 1 s"))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(got.frame, sent);
        let now = now_ns();
        let age = now.abs_diff(got.t_ns);
        assert!(
            age < 1_000_000_000,
            "kernel timestamp {} is {} ns from now {}",
            got.t_ns,
            age,
            now
        );
        // Own frames are not echoed to the sending socket.
        let own = timeout(Duration::from_millis(100), a.recv()).await;
        assert!(own.is_err(), "the sender received its own frame: {own:?}");
        // Extended and RTR frames survive the trip too.
        let ext =
            CanFrame::try_new(0x1234_5678, true, &[9, 8, 7]).unwrap_or_else(|e| panic!("{e}"));
        a.send(&ext).await.unwrap_or_else(|e| panic!("{e}"));
        let got = timeout(Duration::from_secs(1), b.recv()).await;
        let got = got
            .unwrap_or_else(|_| panic!("no extended frame"))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(got.frame, ext);
    }

    /// Sets vcan1's MTU to CANFD_MTU (needs root; the guest of tests/vcan/run is root).
    fn vcan1_fd_capable() -> bool {
        let sh = "ip link set vcan1 down && ip link set vcan1 mtu 72 && ip link set vcan1 up";
        std::process::Command::new("sh")
            .args(["-c", sh])
            .status()
            .is_ok_and(|s| s.success())
    }

    #[tokio::test]
    #[cfg_attr(
        not(feature = "vcan"),
        ignore = "needs vcan0: run tests/vcan/run-tests"
    )]
    async fn vcan_can_fd_frames_are_skipped_and_counted_and_classic_frames_still_flow() {
        use socketcan::{EmbeddedFrame as _, Socket as _};
        assert!(
            vcan1_fd_capable(),
            "cannot switch vcan1 to CAN FD (mtu 72): the guest runs as root"
        );
        let rx = CanBus::open("vcan1").unwrap_or_else(|e| panic!("{e}"));
        let fd_tx = socketcan::CanFdSocket::open("vcan1").unwrap_or_else(|e| panic!("{e}"));
        let id = socketcan::StandardId::new(0x321).unwrap_or(socketcan::StandardId::ZERO);
        let fd_frame = socketcan::CanFdFrame::new(id, &[0xAB; 12]).unwrap_or_default();
        fd_tx
            .write_frame(&fd_frame)
            .unwrap_or_else(|e| panic!("{e}"));
        let tx = CanBus::open("vcan1").unwrap_or_else(|e| panic!("{e}"));
        tx.send(&CanFrame::new(0x100, &[5]))
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let got = timeout(Duration::from_secs(1), rx.recv())
            .await
            .unwrap_or_else(|_| panic!("nothing within 1 s"));
        assert_eq!(
            got.map(|t| t.frame.id).ok(),
            Some(0x100),
            "the FD frame is skipped"
        );
        assert_eq!(rx.can_fd_skipped(), 1);
    }

    #[tokio::test]
    #[cfg_attr(
        not(feature = "vcan"),
        ignore = "needs vcan0: run tests/vcan/run-tests"
    )]
    async fn vcan_refuses_to_send_error_frames_and_names_the_interface() {
        let a = open();
        let mut f = CanFrame::new(0x10, &[]);
        f.error = true;
        let e = a.send(&f).await.unwrap_err();
        assert!(
            matches!(e, TransportError::BadFrame { .. }) && e.to_string().contains(IFACE),
            "{e}"
        );
        assert_eq!(a.iface(), IFACE);
    }
}
