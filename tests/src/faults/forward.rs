//! A Unix socket forwarded to a TCP port, so the harness, outside every namespace, can read an
//! agent's HTTP view on its namespace's loopback: a Unix socket's path is reachable from any
//! network namespace, and the emulated links are not on this path.

use anyhow::{Context, Result};
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;

/// Binds `path` (replacing a stale socket file) and forwards each connection to `target`, for
/// ever.
pub fn serve(path: &Path, target: SocketAddr) -> Result<()> {
    if path.exists() {
        std::fs::remove_file(path).with_context(|| format!("removing {}", path.display()))?;
    }
    let listener =
        UnixListener::bind(path).with_context(|| format!("binding {}", path.display()))?;
    for conn in listener.incoming() {
        let result = conn.map_err(anyhow::Error::from).and_then(|client| {
            let server =
                TcpStream::connect(target).with_context(|| format!("connecting to {target}"))?;
            pump(client.try_clone()?, server.try_clone()?, "up")?;
            pump_back(server, client)
        });
        if let Err(e) = result {
            eprintln!("forward: {e:#}");
        }
    }
    Ok(())
}

fn pump(mut from: UnixStream, mut to: TcpStream, name: &str) -> Result<()> {
    std::thread::Builder::new()
        .name(format!("forward-{name}"))
        .spawn(move || {
            // Either side gone ends the copy; the other side then sees its end too.
            std::io::copy(&mut from, &mut to).ok();
            to.shutdown(Shutdown::Write).ok();
        })
        .context("starting a forward")?;
    Ok(())
}

fn pump_back(mut from: TcpStream, mut to: UnixStream) -> Result<()> {
    std::thread::Builder::new()
        .name("forward-down".to_owned())
        .spawn(move || {
            let mut buf = [0u8; 16 * 1024];
            loop {
                match from.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => {
                        if buf.get(..n).is_none_or(|b| to.write_all(b).is_err()) {
                            break;
                        }
                    }
                }
            }
            to.shutdown(Shutdown::Write).ok();
        })
        .context("starting a forward")?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::TcpListener;

    #[test]
    fn a_request_on_the_socket_reaches_the_port_and_the_answer_comes_back() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let target = listener.local_addr().unwrap();
        std::thread::spawn(move || {
            let (mut c, _) = listener.accept().unwrap();
            let mut buf = [0u8; 5];
            c.read_exact(&mut buf).unwrap();
            assert_eq!(&buf, b"hello");
            c.write_all(b"world").unwrap();
        });
        let dir = tempfile::tempdir().unwrap();
        let sock = dir.path().join("s");
        let path = sock.clone();
        std::thread::spawn(move || serve(&path, target).unwrap());
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        let mut conn = loop {
            match UnixStream::connect(&sock) {
                Ok(c) => break c,
                Err(_) if std::time::Instant::now() < deadline => {
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
                Err(e) => panic!("{e}"),
            }
        };
        conn.write_all(b"hello").unwrap();
        let mut got = String::new();
        conn.read_to_string(&mut got).unwrap();
        assert_eq!(got, "world");
    }
}
