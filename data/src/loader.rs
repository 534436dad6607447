//! A prefetching loader: a thread prepares items `depth` ahead of the training loop (reading cache
//! shards, decoding frames), so the GPU does not wait on the disk or the JPEG decoder.

use std::sync::mpsc::{sync_channel, Receiver};
use std::thread::JoinHandle;

use crate::Result;

/// Items `make(i)` for each `i` of `order`, made on a background thread, yielded in order. Dropping
/// the loader stops the thread after the item it is making.
pub struct Loader<T: Send + 'static> {
    rx: Option<Receiver<(usize, Result<T>)>>,
    thread: Option<JoinHandle<()>>,
}

impl<T: Send + 'static> Loader<T> {
    pub fn new<F>(order: Vec<usize>, depth: usize, make: F) -> Loader<T>
    where
        F: Fn(usize) -> Result<T> + Send + 'static,
    {
        let (tx, rx) = sync_channel(depth.max(1));
        let thread = std::thread::Builder::new()
            .name("ogd-loader".into())
            .spawn(move || {
                for i in order {
                    let item = make(i);
                    let failed = item.is_err();
                    // The receiver is gone: the loop stopped early.
                    if tx.send((i, item)).is_err() || failed {
                        break;
                    }
                }
            })
            .expect("spawning the loader thread");
        Loader { rx: Some(rx), thread: Some(thread) }
    }
}

impl<T: Send + 'static> Iterator for Loader<T> {
    /// (index in the source, item)
    type Item = (usize, Result<T>);

    fn next(&mut self) -> Option<Self::Item> {
        self.rx.as_ref()?.recv().ok()
    }
}

impl<T: Send + 'static> Drop for Loader<T> {
    fn drop(&mut self) {
        drop(self.rx.take()); // unblocks a send in progress
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DataError;

    #[test]
    fn yields_in_order_stops_at_an_error_and_on_drop() {
        let l = Loader::new(vec![3, 1, 2], 2, |i| Ok(i * 10));
        assert_eq!(l.map(|(i, r)| (i, r.unwrap())).collect::<Vec<_>>(), vec![(3, 30), (1, 10), (2, 20)]);
        let l = Loader::new(vec![0, 1, 2, 3], 1, |i| if i == 1 { Err(DataError::BadInput { what: "item 1".into(), message: "bad".into() }) } else { Ok(i) });
        let got: Vec<_> = l.collect();
        assert_eq!(got.len(), 2);
        assert!(got[1].1.is_err());
        let mut l = Loader::new((0..1000).collect(), 2, Ok);
        assert_eq!(l.next().unwrap().0, 0);
        drop(l); // must not hang
    }
}
