//! The ranks of `ogd launch` (or of any torchrun-style launcher: RANK, WORLD_SIZE, MASTER_ADDR,
//! MASTER_PORT) where there is no MPI runtime, as on the GPU machines: a TCP star. Rank 0 listens on
//! MASTER_ADDR:MASTER_PORT, every other rank connects and says who it is. Collectives go through rank
//! 0 (gather, combine in rank order, send back): what travels on the host is small (a LoRA gradient of
//! a few MB, a handful of loss numbers, the NCCL id), and the rank order makes every sum deterministic.
//! A peer that dies closes its socket and one that hangs runs into the timeout; either way the error
//! names the rank, its node and host (each rank says them when it joins), so on a multi-node run the
//! log of rank 0 says where to look.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::time::{Duration, Instant};

use crate::{ParallelError, Result};

const MAGIC: u32 = 0x6f67_6432; // "ogd2": rank, node, host name

pub struct TcpGroup {
    rank: usize,
    size: usize,
    /// Rank 0: the stream of rank r at r - 1. Others: the one stream to rank 0.
    streams: Vec<TcpStream>,
    /// "rank r on node n (host h)" of each stream's peer, for errors.
    peers: Vec<String>,
    timeout: Duration,
}

fn peer_err(peer: &str, timeout: Duration) -> impl Fn(std::io::Error) -> ParallelError + '_ {
    move |e| {
        match e.kind() {
            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut => {
                ParallelError::Peer(format!("{peer} sent nothing for {} s: it hangs or is stuck before this collective (parallel.timeout_s)", timeout.as_secs()))
            }
            std::io::ErrorKind::UnexpectedEof | std::io::ErrorKind::ConnectionReset | std::io::ErrorKind::BrokenPipe => {
                ParallelError::PeerExited(format!("{peer} closed its connection: it exited or was killed (its own log says why)"))
            }
            _ => ParallelError::Peer(format!("{peer}: {e}")),
        }
    }
}

/// This machine's name, as the other ranks' errors show it.
fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_string()).ok().filter(|h| !h.is_empty()).or_else(|| std::env::var("HOSTNAME").ok()).unwrap_or_else(|| "?".into())
}

/// Where rank 0 listens: the loopback address itself for a loopback run; else every interface
/// (MASTER_ADDR may name this machine by an address its own resolver maps elsewhere, as
/// Debian's 127.0.1.1 for the host name), as torchrun's store does.
fn listen_addr(addr: &str) -> &str {
    let loopback = addr == "localhost" || addr.parse::<std::net::IpAddr>().is_ok_and(|a| a.is_loopback());
    if loopback {
        addr
    } else {
        "0.0.0.0"
    }
}

impl TcpGroup {
    /// Join the group as rank `rank` of `size` on node `node`: rank 0 listens at `addr:port` and
    /// waits for the others; the others connect (retrying while rank 0 starts up). Both give up
    /// after `timeout`, naming who is missing.
    pub fn connect(rank: usize, size: usize, node: usize, addr: &str, port: u16, timeout: Duration) -> Result<TcpGroup> {
        let deadline = Instant::now() + timeout;
        let mut streams = Vec::new();
        let mut peers = Vec::new();
        if rank == 0 {
            let bind = listen_addr(addr);
            let listener = TcpListener::bind((bind, port)).map_err(|e| ParallelError::Peer(format!("rank 0 cannot listen on {bind}:{port} (MASTER_ADDR {addr}, MASTER_PORT): {e}")))?;
            listener.set_nonblocking(true).map_err(|e| ParallelError::Peer(e.to_string()))?;
            let mut by_rank: Vec<Option<(TcpStream, String)>> = (1..size).map(|_| None).collect();
            while by_rank.iter().any(Option::is_none) {
                match listener.accept() {
                    Ok((s, from)) => {
                        s.set_nonblocking(false).map_err(|e| ParallelError::Peer(e.to_string()))?;
                        s.set_read_timeout(Some(timeout)).map_err(|e| ParallelError::Peer(e.to_string()))?;
                        let joining = |e: std::io::Error| ParallelError::Peer(format!("a rank connecting from {from} to {addr}:{port}: {e}"));
                        let mut hello = [0u8; 14];
                        (&s).read_exact(&mut hello).map_err(joining)?;
                        let word = |i: usize| u32::from_le_bytes(hello[i..i + 4].try_into().expect("4"));
                        let (magic, r, n) = (word(0), word(4) as usize, word(8) as usize);
                        if magic != MAGIC || r == 0 || r >= size || by_rank[r - 1].is_some() {
                            return Err(ParallelError::Peer(format!("{addr}:{port}: a connection from {from} that is not a new ogd rank of {size} (rank {r}): is another run, or another ogd version, using MASTER_PORT?")));
                        }
                        let mut host = vec![0u8; u16::from_le_bytes([hello[12], hello[13]]) as usize];
                        (&s).read_exact(&mut host).map_err(joining)?;
                        let _ = s.set_nodelay(true);
                        by_rank[r - 1] = Some((s, format!("rank {r} on node {n} (host {})", String::from_utf8_lossy(&host))));
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        if Instant::now() > deadline {
                            let missing: Vec<String> = by_rank.iter().enumerate().filter(|(_, s)| s.is_none()).map(|(i, _)| (i + 1).to_string()).collect();
                            return Err(ParallelError::Peer(format!("rank(s) {} did not connect to {addr}:{port} within {} s", missing.join(", "), timeout.as_secs())));
                        }
                        std::thread::sleep(Duration::from_millis(10));
                    }
                    Err(e) => return Err(ParallelError::Peer(format!("accepting ranks on {addr}:{port}: {e}"))),
                }
            }
            (streams, peers) = by_rank.into_iter().map(|s| s.expect("all connected")).unzip();
        } else {
            let s = loop {
                match TcpStream::connect((addr, port)) {
                    Ok(s) => break s,
                    Err(e) if Instant::now() > deadline => {
                        return Err(ParallelError::Peer(format!("rank {rank} could not reach rank 0 at {addr}:{port} within {} s: {e}", timeout.as_secs())));
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(20)),
                }
            };
            let _ = s.set_nodelay(true);
            s.set_read_timeout(Some(timeout)).map_err(|e| ParallelError::Peer(e.to_string()))?;
            let host = host_name();
            let host = &host.as_bytes()[..host.len().min(255)];
            let mut hello = MAGIC.to_le_bytes().to_vec();
            hello.extend((rank as u32).to_le_bytes());
            hello.extend((node as u32).to_le_bytes());
            hello.extend((host.len() as u16).to_le_bytes());
            hello.extend(host);
            let hub = format!("rank 0 at {addr}:{port}");
            (&s).write_all(&hello).map_err(peer_err(&hub, timeout))?;
            streams.push(s);
            peers.push(hub);
        }
        Ok(TcpGroup { rank, size, streams, peers, timeout })
    }

    pub fn rank(&self) -> usize {
        self.rank
    }

    pub fn size(&self) -> usize {
        self.size
    }

    fn send(&self, i: usize, bytes: &[u8]) -> Result<()> {
        let mut w = &self.streams[i];
        let peer = &self.peers[i];
        w.write_all(&(bytes.len() as u64).to_le_bytes()).map_err(peer_err(peer, self.timeout))?;
        w.write_all(bytes).map_err(peer_err(peer, self.timeout))?;
        Ok(())
    }

    fn recv(&self, i: usize, len: usize) -> Result<Vec<u8>> {
        let mut r = &self.streams[i];
        let peer = &self.peers[i];
        let mut n = [0u8; 8];
        r.read_exact(&mut n).map_err(peer_err(peer, self.timeout))?;
        let n = u64::from_le_bytes(n) as usize;
        if n != len {
            return Err(ParallelError::Peer(format!("{peer} sent {n} bytes where {len} were expected: the ranks are in different collectives (they run different jobs?)")));
        }
        let mut buf = vec![0u8; n];
        r.read_exact(&mut buf).map_err(peer_err(peer, self.timeout))?;
        Ok(buf)
    }

    /// Every rank's `send` (one length everywhere), concatenated in rank order, on every rank.
    pub fn all_gather_bytes(&self, send: &[u8]) -> Result<Vec<u8>> {
        if self.rank == 0 {
            let mut all = send.to_vec();
            for r in 1..self.size {
                all.extend(self.recv(r - 1, send.len())?);
            }
            for r in 1..self.size {
                self.send(r - 1, &all)?;
            }
            Ok(all)
        } else {
            self.send(0, send)?;
            self.recv(0, send.len() * self.size)
        }
    }

    /// Rank 0's `buf` on every rank.
    pub fn broadcast_bytes(&self, buf: &mut [u8]) -> Result<()> {
        if self.rank == 0 {
            for r in 1..self.size {
                self.send(r - 1, buf)?;
            }
        } else {
            buf.copy_from_slice(&self.recv(0, buf.len())?);
        }
        Ok(())
    }

    /// In-place element-wise sum over the ranks, added in rank order (the same bits on every rank).
    pub fn all_reduce_sum_f32(&self, buf: &mut [f32]) -> Result<()> {
        let bytes: Vec<u8> = buf.iter().flat_map(|x| x.to_le_bytes()).collect();
        let all = self.all_gather_bytes(&bytes)?;
        let n = buf.len();
        for (i, x) in buf.iter_mut().enumerate() {
            let mut s = 0f32;
            for r in 0..self.size {
                let at = (r * n + i) * 4;
                s += f32::from_le_bytes(all[at..at + 4].try_into().expect("4"));
            }
            *x = s;
        }
        Ok(())
    }

    /// Element-wise sum of `values` over the ranks, in rank order, on every rank.
    pub fn all_reduce_sum(&self, values: &[f64]) -> Result<Vec<f64>> {
        let bytes: Vec<u8> = values.iter().flat_map(|x| x.to_le_bytes()).collect();
        let all = self.all_gather_bytes(&bytes)?;
        let n = values.len();
        Ok((0..n)
            .map(|i| (0..self.size).map(|r| f64::from_le_bytes(all[(r * n + i) * 8..(r * n + i + 1) * 8].try_into().expect("8"))).sum())
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn free_port() -> u16 {
        TcpListener::bind(("127.0.0.1", 0)).unwrap().local_addr().unwrap().port()
    }

    /// Three ranks in threads: sums, gathers and the broadcast agree on every rank; a rank that leaves
    /// is named by the others.
    #[test]
    fn three_ranks_reduce_gather_broadcast_and_name_a_dead_one() {
        let port = free_port();
        let t = Duration::from_secs(20);
        let handles: Vec<_> = (0..3)
            .map(|rank| {
                std::thread::spawn(move || {
                    let g = TcpGroup::connect(rank, 3, rank, "127.0.0.1", port, t).unwrap();
                    let mut buf = vec![rank as f32 + 0.5, 1.0, -(rank as f32)];
                    g.all_reduce_sum_f32(&mut buf).unwrap();
                    let sums = g.all_reduce_sum(&[rank as f64, 2.0]).unwrap();
                    let gathered = g.all_gather_bytes(&[rank as u8; 2]).unwrap();
                    let mut id = if rank == 0 { [7u8; 16] } else { [0u8; 16] };
                    g.broadcast_bytes(&mut id).unwrap();
                    // Rank 2 leaves; rank 0 and 1 find out at the next collective.
                    let next = if rank == 2 { None } else { Some(g.all_reduce_sum(&[1.0]).map_err(|e| e.to_string())) };
                    (buf, sums, gathered, id, next)
                })
            })
            .collect();
        let results: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
        for (rank, (buf, sums, gathered, id, next)) in results.into_iter().enumerate() {
            assert_eq!(buf, vec![0.5 + 1.5 + 2.5, 3.0, -3.0]);
            assert_eq!(sums, vec![3.0, 6.0]);
            assert_eq!(gathered, vec![0, 0, 1, 1, 2, 2]);
            assert_eq!(id, [7u8; 16]);
            if let Some(next) = next {
                let e = next.unwrap_err();
                // Rank 0 (the hub) sees rank 2 go; rank 1, connected to the hub only, sees the hub
                // close once rank 0 has failed.
                let named = if rank == 0 { format!("rank 2 on node 2 (host {}) closed its connection", host_name()) } else { format!("rank 0 at 127.0.0.1:{port} closed its connection") };
                assert!(e.contains(&named), "rank {rank}: {e}");
            }
        }
    }

    #[test]
    fn a_missing_rank_is_named_after_the_timeout() {
        let port = free_port();
        let e = TcpGroup::connect(0, 2, 0, "127.0.0.1", port, Duration::from_millis(300)).err().unwrap().to_string();
        assert!(e.contains("rank(s) 1 did not connect"), "{e}");
    }
}
