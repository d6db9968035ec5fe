//! Worker processes that stream their results as JSON lines on stdout (`actor evaluate` and
//! `actor collect` with `--processes P`): one reader thread per worker feeds a channel, so
//! results are taken in arrival order; stderr is kept for the error message of a worker that fails.

use std::io::{BufRead, BufReader, Read};
use std::process::Child;

use serde::de::DeserializeOwned;

/// Takes every line of every child (each a JSON `T`) as it arrives and hands it to `each` with the
/// worker's index, then waits for all children. The first failure wins and stops further `each`
/// calls: an error `each` returns, an unreadable line, or a worker that exits unsuccessfully (its
/// message holds the last five lines of its stderr). `worker_error(worker, message)` makes the
/// caller's error for the last three.
pub fn stream_json_lines<T, E>(
    mut children: Vec<Child>,
    mut each: impl FnMut(usize, T) -> Result<(), E>,
    worker_error: impl Fn(usize, String) -> E,
) -> Result<(), E>
where
    T: DeserializeOwned + Send + 'static,
{
    let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<T, String>)>();
    let mut readers = Vec::new();
    let mut stderrs = Vec::new();
    for (w, c) in children.iter_mut().enumerate() {
        let out = c.stdout.take().expect("worker stdout is piped");
        let tx = tx.clone();
        readers.push(std::thread::spawn(move || {
            for line in BufReader::new(out).lines() {
                let msg = match line {
                    Ok(l) => serde_json::from_str::<T>(&l).map_err(|e| format!("unreadable result line ({e}): {l}")),
                    Err(e) => Err(e.to_string()),
                };
                let bad = msg.is_err();
                if tx.send((w, msg)).is_err() || bad {
                    break;
                }
            }
        }));
        let err = c.stderr.take().expect("worker stderr is piped");
        stderrs.push(std::thread::spawn(move || {
            let mut s = String::new();
            let _ = BufReader::new(err).read_to_string(&mut s);
            s
        }));
    }
    drop(tx);
    let mut failure = None;
    for (w, msg) in rx {
        match msg {
            Ok(item) if failure.is_none() => {
                if let Err(e) = each(w, item) {
                    failure = Some(e);
                }
            }
            Ok(_) => {}
            Err(message) => {
                failure.get_or_insert(worker_error(w, message));
            }
        }
    }
    for (w, (mut c, e)) in children.into_iter().zip(stderrs).enumerate() {
        let status = c.wait().map_err(|e| worker_error(w, e.to_string()))?;
        let err = e.join().unwrap_or_default();
        if !status.success() && failure.is_none() {
            let tail: Vec<&str> = err.lines().rev().take(5).collect::<Vec<_>>().into_iter().rev().collect();
            failure = Some(worker_error(w, format!("{status}: {}", tail.join(" | "))));
        }
    }
    for r in readers {
        let _ = r.join();
    }
    failure.map_or(Ok(()), Err)
}
