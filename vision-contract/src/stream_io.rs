//! Tokio adapters of the frame stream over TCP and Unix sockets: the rig's server and
//! the agent's client. The protocol logic is `stream`; this only moves bytes.
//!
//! A slow or vanished receiver never stalls the sender: frames wait in a queue of
//! `QUEUE_FRAMES`, and a frame offered to a full queue is dropped and counted.

use std::path::PathBuf;
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::{TcpListener, UnixListener};
use tokio::sync::mpsc;

use crate::error::{Error, Result};
use crate::stream::{self, Answer, Decoder, End, FrameHeader, Message, ProtocolError};

/// Frames that may wait for a receiver before new ones are dropped.
pub const QUEUE_FRAMES: usize = 2;

type Reader = Box<dyn AsyncRead + Send + Unpin>;
type Writer = Box<dyn AsyncWrite + Send + Unpin>;

/// Where a frame stream lives: `tcp://HOST:PORT` or `unix:///PATH`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    Tcp(String),
    Unix(PathBuf),
}

impl FromStr for Endpoint {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        if let Some(addr) = s.strip_prefix("tcp://") {
            if addr.rsplit_once(':').is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok()) {
                return Ok(Endpoint::Tcp(addr.to_string()));
            }
            return Err(format!("{s}: expected tcp://HOST:PORT"));
        }
        if let Some(path) = s.strip_prefix("unix://") {
            if path.starts_with('/') {
                return Ok(Endpoint::Unix(PathBuf::from(path)));
            }
            return Err(format!("{s}: expected unix:///ABSOLUTE/PATH"));
        }
        Err(format!("{s}: expected tcp://HOST:PORT or unix:///PATH"))
    }
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Endpoint::Tcp(a) => write!(f, "tcp://{a}"),
            Endpoint::Unix(p) => write!(f, "unix://{}", p.display()),
        }
    }
}

enum Listener {
    Tcp(TcpListener),
    Unix(UnixListener, PathBuf),
}

/// The rig's side: listens for the agent.
pub struct FrameServer {
    listener: Listener,
    pub endpoint: Endpoint,
}

impl Drop for FrameServer {
    fn drop(&mut self) {
        if let Listener::Unix(_, path) = &self.listener {
            let _ = std::fs::remove_file(path);
        }
    }
}

impl FrameServer {
    /// Binds; a TCP port 0 is resolved in `endpoint`. A stale Unix socket file is
    /// replaced.
    pub async fn bind(endpoint: &Endpoint) -> Result<Self> {
        match endpoint {
            Endpoint::Tcp(addr) => {
                let l = TcpListener::bind(addr).await.map_err(Error::Transport)?;
                let local = l.local_addr().map_err(Error::Transport)?;
                Ok(Self { listener: Listener::Tcp(l), endpoint: Endpoint::Tcp(local.to_string()) })
            }
            Endpoint::Unix(path) => {
                let _ = std::fs::remove_file(path);
                let l = UnixListener::bind(path).map_err(Error::Transport)?;
                Ok(Self { listener: Listener::Unix(l, path.clone()), endpoint: endpoint.clone() })
            }
        }
    }

    /// Waits for the agent to connect.
    pub async fn accept(&self) -> Result<FrameLink> {
        let (reader, writer): (Reader, Writer) = match &self.listener {
            Listener::Tcp(l) => {
                let (s, _) = l.accept().await.map_err(Error::Transport)?;
                let _ = s.set_nodelay(true);
                let (r, w) = s.into_split();
                (Box::new(r), Box::new(w))
            }
            Listener::Unix(l, _) => {
                let (s, _) = l.accept().await.map_err(Error::Transport)?;
                let (r, w) = s.into_split();
                (Box::new(r), Box::new(w))
            }
        };
        Ok(FrameLink::start(reader, writer))
    }
}

/// What became of an offered frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Offer {
    Queued,
    /// The queue was full (a slow receiver) or the receiver is gone.
    Dropped,
}

enum Outgoing {
    Bytes(Vec<u8>),
    Close,
}

/// One connected agent, seen from the rig.
pub struct FrameLink {
    tx: mpsc::Sender<Outgoing>,
    answers: mpsc::Receiver<Result<Answer, String>>,
    dropped: Arc<AtomicU64>,
    gone: Arc<AtomicBool>,
    writer: tokio::task::JoinHandle<()>,
}

impl FrameLink {
    fn start(mut reader: Reader, mut writer: Writer) -> Self {
        let (tx, mut rx) = mpsc::channel::<Outgoing>(QUEUE_FRAMES);
        let (answer_tx, answers) = mpsc::channel(1024);
        let gone = Arc::new(AtomicBool::new(false));
        let gone_w = gone.clone();
        let writer = tokio::spawn(async move {
            while let Some(item) = rx.recv().await {
                match item {
                    Outgoing::Bytes(bytes) => {
                        if writer.write_all(&bytes).await.is_err() {
                            gone_w.store(true, Ordering::Relaxed);
                            return;
                        }
                    }
                    Outgoing::Close => break,
                }
            }
            let _ = writer.flush().await;
            let _ = writer.shutdown().await;
        });
        let gone_r = gone.clone();
        tokio::spawn(async move {
            let mut decoder = Decoder::new();
            let mut buf = vec![0u8; 4096];
            loop {
                match reader.read(&mut buf).await {
                    Ok(0) | Err(_) => {
                        if let Err(e) = decoder.finish() {
                            let _ = answer_tx.send(Err(e.to_string())).await;
                        }
                        break;
                    }
                    Ok(n) => decoder.push(&buf[..n]),
                }
                loop {
                    match decoder.next() {
                        Ok(Some(Message::Answer(a))) => {
                            if answer_tx.send(Ok(a)).await.is_err() {
                                return;
                            }
                        }
                        Ok(Some(_)) => {
                            let _ = answer_tx.send(Err("the agent sent something other than an answer".into())).await;
                            gone_r.store(true, Ordering::Relaxed);
                            return;
                        }
                        Ok(None) => break,
                        Err(e) => {
                            let _ = answer_tx.send(Err(e.to_string())).await;
                            gone_r.store(true, Ordering::Relaxed);
                            return;
                        }
                    }
                }
            }
            gone_r.store(true, Ordering::Relaxed);
        });
        Self { tx, answers, dropped: Arc::new(AtomicU64::new(0)), gone, writer }
    }

    /// Queues a frame without waiting; the header's `dropped_frames` is filled in.
    pub fn offer(&self, header: &FrameHeader, pixels: &[u8]) -> Result<Offer> {
        if self.gone.load(Ordering::Relaxed) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return Ok(Offer::Dropped);
        }
        let mut header = header.clone();
        header.dropped_frames = self.dropped.load(Ordering::Relaxed).min(u32::MAX as u64) as u32;
        let mut bytes = Vec::with_capacity(stream::ENVELOPE_LEN + stream::FRAME_HEADER_LEN + pixels.len());
        stream::encode_frame(&header, pixels, &mut bytes).map_err(Error::Protocol)?;
        match self.tx.try_send(Outgoing::Bytes(bytes)) {
            Ok(()) => Ok(Offer::Queued),
            Err(_) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
                Ok(Offer::Dropped)
            }
        }
    }

    /// Frames dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    pub fn is_gone(&self) -> bool {
        self.gone.load(Ordering::Relaxed)
    }

    /// The next answer; None once the agent has closed its side.
    pub async fn next_answer(&mut self) -> Option<Result<Answer>> {
        self.answers.recv().await.map(|r| r.map_err(|m| Error::Protocol(ProtocolError::BadFrameHeader(m))))
    }

    /// Closes the stream without an END after the queued frames, as a camera that
    /// dies does (the receiver sees the stream stop); later frames are dropped.
    pub async fn close(&self) {
        let _ = self.tx.send(Outgoing::Close).await;
        self.gone.store(true, Ordering::Relaxed);
    }

    /// Ends the stream explicitly: sends END after the queued frames, then closes.
    pub async fn end(self, end: &End) {
        let mut bytes = Vec::new();
        stream::encode_end(end, &mut bytes);
        let _ = self.tx.send(Outgoing::Bytes(bytes)).await;
        let _ = self.tx.send(Outgoing::Close).await;
        let _ = self.writer.await;
    }
}

/// The agent's side.
pub struct FrameClient {
    reader: Reader,
    writer: Writer,
    decoder: Decoder,
    out: Vec<u8>,
}

/// The most the client reads at once outside a frame's pixels.
const READ_SIZE: usize = 1 << 16;

/// One read of at most `most` bytes appended to `target`, without zeroing the room
/// first; 0 at the end of the stream.
async fn read_appending(reader: &mut Reader, target: &mut Vec<u8>, most: usize) -> std::io::Result<usize> {
    target.reserve(most);
    let mut room = tokio::io::ReadBuf::uninit(&mut target.spare_capacity_mut()[..most]);
    std::future::poll_fn(|cx| std::pin::Pin::new(&mut *reader).poll_read(cx, &mut room)).await?;
    let n = room.filled().len();
    // SAFETY: the reader initialised the first n bytes of the spare capacity (ReadBuf
    // counts what it filled), and n <= most <= the capacity reserved above.
    unsafe { target.set_len(target.len() + n) };
    Ok(n)
}

impl FrameClient {
    pub async fn connect(endpoint: &Endpoint) -> Result<Self> {
        let (reader, writer): (Reader, Writer) = match endpoint {
            Endpoint::Tcp(addr) => {
                let s = tokio::net::TcpStream::connect(addr).await.map_err(Error::Transport)?;
                let _ = s.set_nodelay(true);
                let (r, w) = s.into_split();
                (Box::new(r), Box::new(w))
            }
            Endpoint::Unix(path) => {
                let s = tokio::net::UnixStream::connect(path).await.map_err(Error::Transport)?;
                let (r, w) = s.into_split();
                (Box::new(r), Box::new(w))
            }
        };
        Ok(Self { reader, writer, decoder: Decoder::new(), out: Vec::with_capacity(64) })
    }

    /// A client over any byte stream: the agent's camera helper's pipe (its standard
    /// output, answered into `tokio::io::sink()`).
    pub fn over(reader: impl AsyncRead + Send + Unpin + 'static, writer: impl AsyncWrite + Send + Unpin + 'static) -> Self {
        Self { reader: Box::new(reader), writer: Box::new(writer), decoder: Decoder::new(), out: Vec::with_capacity(64) }
    }

    /// The next frame or the end of the stream. A connection closed without END, or
    /// inside a message, is an error.
    pub async fn next(&mut self) -> Result<Message> {
        loop {
            if let Some(m) = self.decoder.next()? {
                return Ok(m);
            }
            // Straight into the decoder: a frame's pixels land in the frame's own vector.
            let (target, most) = self.decoder.append_target(READ_SIZE);
            let n = read_appending(&mut self.reader, target, most).await.map_err(Error::Transport)?;
            if n == 0 {
                self.decoder.finish()?;
                return Err(Error::Transport(std::io::Error::new(
                    std::io::ErrorKind::UnexpectedEof,
                    "the rig closed the frame stream without an END",
                )));
            }
        }
    }

    pub async fn answer(&mut self, answer: &Answer) -> Result<()> {
        self.out.clear();
        stream::encode_answer(answer, &mut self.out);
        self.writer.write_all(&self.out).await.map_err(Error::Transport)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stream::{EndReason, PixelFormat};
    use std::time::Duration;

    fn header(seq: u64, w: u32, h: u32) -> FrameHeader {
        FrameHeader {
            sequence: seq,
            capture_time_us: seq * 33_333,
            mavlink_barrier: Some((seq % 256) as u8),
            pixel_format: PixelFormat::Mono8,
            width: w,
            height: h,
            stride: w,
            dropped_frames: 0,
        }
    }

    async fn round_trip(endpoint: Endpoint) {
        let server = FrameServer::bind(&endpoint).await.unwrap();
        let at = server.endpoint.clone();
        let client = tokio::spawn(async move {
            let mut c = FrameClient::connect(&at).await.unwrap();
            let mut seen = Vec::new();
            loop {
                match tokio::time::timeout(Duration::from_secs(5), c.next()).await.unwrap().unwrap() {
                    Message::Frame(f) => {
                        c.answer(&Answer { sequence: f.header.sequence, last_mavlink_sequence: Some(9), detected: false, last: false, processing_us: 1 }).await.unwrap();
                        seen.push(f);
                    }
                    Message::End(e) => return (seen, e),
                    Message::Answer(_) => panic!("answer from the rig"),
                }
            }
        });
        let mut link = tokio::time::timeout(Duration::from_secs(5), server.accept()).await.unwrap().unwrap();
        let pixels: Vec<u8> = (0..64 * 48).map(|i| i as u8).collect();
        for seq in 0..5 {
            assert_eq!(link.offer(&header(seq, 64, 48), &pixels).unwrap(), Offer::Queued);
            let a = tokio::time::timeout(Duration::from_secs(5), link.next_answer()).await.unwrap().unwrap().unwrap();
            assert_eq!(a.sequence, seq);
        }
        link.end(&End { reason: EndReason::Finished, message: "done".into() }).await;
        let (seen, end) = client.await.unwrap();
        assert_eq!(seen.len(), 5);
        assert_eq!(seen[3].pixels, pixels);
        assert_eq!(end.reason, EndReason::Finished);
    }

    #[tokio::test]
    async fn tcp_round_trip() {
        round_trip("tcp://127.0.0.1:0".parse().unwrap()).await;
    }

    #[tokio::test]
    async fn unix_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        round_trip(Endpoint::Unix(dir.path().join("frames.sock"))).await;
    }

    #[tokio::test]
    async fn a_client_that_stops_reading_does_not_stall_the_server() {
        let server = FrameServer::bind(&"tcp://127.0.0.1:0".parse().unwrap()).await.unwrap();
        let at = server.endpoint.clone();
        // Connects and never reads.
        let _client = FrameClient::connect(&at).await.unwrap();
        let link = server.accept().await.unwrap();
        let pixels = vec![0u8; 640 * 480];
        let started = std::time::Instant::now();
        let mut dropped = 0;
        for seq in 0..2000 {
            if link.offer(&header(seq, 640, 480), &pixels).unwrap() == Offer::Dropped {
                dropped += 1;
            }
        }
        // Offering never blocks; most frames are dropped once the socket is full.
        assert!(started.elapsed() < Duration::from_secs(5));
        assert!(dropped > 1500, "dropped {dropped}");
        assert_eq!(link.dropped(), dropped);
    }

    #[test]
    fn endpoints_parse() {
        assert_eq!("tcp://127.0.0.1:5760".parse::<Endpoint>().unwrap(), Endpoint::Tcp("127.0.0.1:5760".into()));
        assert!("unix://relative".parse::<Endpoint>().is_err());
        assert!("udp://x:1".parse::<Endpoint>().is_err());
    }
}
