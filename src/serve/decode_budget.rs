//! Bounds the memory that decoding images can take at once. A JPEG or PNG of a few kilobytes can
//! decode to 4096 x 4096 pixels (48 MiB of RGB, more while converting): a dozen at once would
//! take a gigabyte. Each request waits until its encoded images' pixels fit the budget. Raw images
//! are not counted: they are already in memory at their full size when the request arrives.
//!
//! After a spike (a request over `SPIKE_PIXELS`) the freed memory is handed back to the kernel
//! once no decoding is left in flight: the binary tells glibc to keep freed memory (fast model
//! passes), which would otherwise keep a spike's peak resident for good.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::engine::ImageData;

/// Pixels per semaphore permit (permits are u32; 4096 x 4096 x 16 is far below that in units).
const UNIT: u64 = 4096;
/// A request decoding more pixels than this counts as a spike (a robot's views are well below:
/// three 640 x 480 cameras are 0.9 Mpx).
pub const SPIKE_PIXELS: u64 = 4 << 20;

struct Inner {
    sem: Arc<Semaphore>,
    units: u32,
    /// A spike ran since memory was last handed back.
    spiked: AtomicBool,
    trims: AtomicU64,
}

/// The shared budget of pixels being decoded.
#[derive(Clone)]
pub struct DecodeBudget(Arc<Inner>);

/// Held while a request's images decode; gives the pixels back when dropped.
pub struct DecodePermit {
    _permit: OwnedSemaphorePermit,
    budget: Arc<Inner>,
}

impl DecodeBudget {
    /// A budget of `max_pixels` decoded pixels in flight (at least one unit of 4096).
    pub fn new(max_pixels: u64) -> Self {
        let units = (max_pixels.div_ceil(UNIT)).clamp(1, Semaphore::MAX_PERMITS as u64) as u32;
        Self(Arc::new(Inner {
            sem: Arc::new(Semaphore::new(units as usize)),
            units,
            spiked: AtomicBool::new(false),
            trims: AtomicU64::new(0),
        }))
    }

    /// Waits until `pixels` fit (a request larger than the whole budget waits for all of it).
    /// `None` when there is nothing to decode.
    pub async fn acquire(&self, pixels: u64) -> Option<DecodePermit> {
        if pixels == 0 {
            return None;
        }
        let want = pixels.div_ceil(UNIT).min(self.0.units as u64) as u32;
        let permit = self.0.sem.clone().acquire_many_owned(want).await.ok()?;
        if pixels > SPIKE_PIXELS {
            self.0.spiked.store(true, Ordering::SeqCst);
        }
        Some(DecodePermit {
            _permit: permit,
            budget: self.0.clone(),
        })
    }

    /// Pixels decoding now.
    pub fn in_flight(&self) -> u64 {
        (self.0.units as u64 - self.0.sem.available_permits() as u64) * UNIT
    }

    /// How often freed memory was handed back to the kernel.
    pub fn trims(&self) -> u64 {
        self.0.trims.load(Ordering::SeqCst)
    }
}

impl Drop for DecodePermit {
    fn drop(&mut self) {
        let b = &self.budget;
        // This permit's units are still held here, so "all others returned" is `units - mine`;
        // checking after the release would race with the next acquire. Approximate is fine: the
        // worst case is one trim too many or one spike trimmed later.
        let others_idle = b.sem.available_permits() as u64 + self.units() == b.units as u64;
        if others_idle && b.spiked.swap(false, Ordering::SeqCst) {
            let inner = b.clone();
            let trim = move || {
                super::memory::release_free_memory();
                inner.trims.fetch_add(1, Ordering::SeqCst);
            };
            match tokio::runtime::Handle::try_current() {
                Ok(rt) => drop(rt.spawn_blocking(trim)),
                Err(_) => trim(),
            }
        }
    }
}

impl DecodePermit {
    fn units(&self) -> u64 {
        self._permit.num_permits() as u64
    }
}

/// Pixels the encoded images will decode to, read from their headers (no decoding). An image
/// whose header cannot be read counts as one unit: decoding it fails at once.
pub fn encoded_pixels<'a>(images: impl Iterator<Item = &'a ImageData>) -> u64 {
    images
        .map(|img| match img {
            ImageData::Raw { .. } => 0,
            ImageData::Encoded(bytes) => image::ImageReader::new(std::io::Cursor::new(bytes))
                .with_guessed_format()
                .ok()
                .and_then(|r| r.into_dimensions().ok())
                .map_or(UNIT, |(w, h)| w as u64 * h as u64),
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::new(w, h);
        let mut buf = std::io::Cursor::new(Vec::new());
        img.write_to(&mut buf, image::ImageFormat::Png).unwrap();
        buf.into_inner()
    }

    #[test]
    fn pixels_come_from_the_headers_of_encoded_images_only() {
        let imgs = [
            ImageData::Encoded(png(300, 200)),
            ImageData::Raw {
                height: 100,
                width: 100,
                data: vec![0; 30_000],
            },
            ImageData::Encoded(b"\x89PNG\r\n\x1a\nbroken".to_vec()),
        ];
        assert_eq!(encoded_pixels(imgs.iter()), 300 * 200 + UNIT);
    }

    #[tokio::test]
    async fn the_budget_bounds_pixels_in_flight_and_trims_after_a_spike() {
        let b = DecodeBudget::new(2 * SPIKE_PIXELS);
        assert!(b.acquire(0).await.is_none());
        let big = b.acquire(SPIKE_PIXELS + 1).await.unwrap();
        let small = b.acquire(1000).await.unwrap();
        assert!(b.in_flight() > SPIKE_PIXELS);
        // No room for another big one until the first goes.
        let b2 = b.clone();
        let waiting = tokio::spawn(async move { b2.acquire(SPIKE_PIXELS).await.is_some() });
        tokio::task::yield_now().await;
        assert!(!waiting.is_finished());
        drop(big);
        assert!(waiting.await.unwrap());
        assert_eq!(b.trims(), 0, "trimmed while decoding was still in flight");
        drop(small);
        for _ in 0..1000 {
            if b.trims() == 1 {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(5)).await;
        }
        assert_eq!(b.trims(), 1);
        assert_eq!(b.in_flight(), 0);
        // A request larger than the whole budget still runs (alone).
        assert!(b.acquire(100 * SPIKE_PIXELS).await.is_some());
    }
}
