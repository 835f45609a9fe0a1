//! Buffers recycled across frames instead of allocated anew: view and mask images (handed back
//! by the writer once on disk) and point clouds. After the first frames a run allocates no more
//! of them, so its peak RSS does not depend on how long it runs, and recycled buffers need
//! neither zeroing nor fresh pages (the splat writes every byte).

use super::plan::Budget;
use crate::error::{Result, try_zeroed};
use crate::render::{Renderer, Surface};
use std::sync::Mutex;

/// A bounded free list.
pub(crate) struct Pool<T> {
    free: Mutex<Vec<T>>,
    /// Items kept at most (more are dropped).
    cap: usize,
}

impl<T> Pool<T> {
    pub(crate) fn new(cap: usize) -> Self {
        Pool {
            free: Mutex::new(Vec::new()),
            cap,
        }
    }

    /// A recycled item, if any.
    pub(crate) fn take(&self) -> Option<T> {
        self.free.lock().ok().and_then(|mut f| f.pop())
    }

    /// A recycled item, or `make()`.
    pub(crate) fn take_or(&self, make: impl FnOnce() -> T) -> T {
        self.take().unwrap_or_else(make)
    }

    /// Gives an item back (dropped when the pool is full).
    pub(crate) fn put(&self, item: T) {
        if let Ok(mut f) = self.free.lock()
            && f.len() < self.cap
        {
            f.push(item);
        }
    }
}

/// A view's RGB (H·W·3 bytes) and mask (H·W bytes) buffers.
pub(crate) struct ViewBuffers {
    /// RGB8, row-major.
    pub rgb: Vec<u8>,
    /// 0/1 per pixel.
    pub mask: Vec<u8>,
}

/// The run's pools, sized by its [`Budget`].
pub(crate) struct Buffers {
    /// Pixels of one output image (W·H).
    n_pix: usize,
    rgb: Pool<Vec<u8>>,
    masks: Pool<Vec<u8>>,
    clouds: Pool<Surface>,
    renderer: Renderer,
}

impl Buffers {
    pub(crate) fn new(out_w: u32, out_h: u32, budget: &Budget, renderer: Renderer) -> Self {
        Buffers {
            n_pix: out_w as usize * out_h as usize,
            rgb: Pool::new(budget.rgb_buffers),
            masks: Pool::new(budget.mask_buffers),
            clouds: Pool::new(budget.clouds),
            renderer,
        }
    }

    /// An H·W·3 view buffer and an H·W mask buffer, with unspecified contents; running out of
    /// memory is an error, not an abort.
    pub(crate) fn view_buffers(&self) -> Result<ViewBuffers> {
        let take = |pool: &Pool<Vec<u8>>, len: usize, what: &str| match pool.take() {
            Some(b) => Ok(b),
            None => try_zeroed(len, || format!("a view's {what} buffer")),
        };
        Ok(ViewBuffers {
            rgb: take(&self.rgb, 3 * self.n_pix, "RGB")?,
            mask: take(&self.masks, self.n_pix, "mask")?,
        })
    }

    /// Gives an image or mask buffer back to its pool (buffers of other sizes are freed).
    pub(crate) fn recycle(&self, buf: Vec<u8>) {
        if buf.len() == 3 * self.n_pix {
            self.rgb.put(buf);
        } else if buf.len() == self.n_pix {
            self.masks.put(buf);
        }
    }

    /// Gives both buffers of a view back.
    pub(crate) fn recycle_view(&self, bufs: ViewBuffers) {
        self.recycle(bufs.rgb);
        self.recycle(bufs.mask);
    }

    /// A surface for the run's renderer (possibly recycled), given back when dropped.
    pub(crate) fn cloud(&self) -> PooledCloud<'_> {
        PooledCloud {
            cloud: self.clouds.take_or(|| Surface::new(&self.renderer)),
            pool: &self.clouds,
        }
    }
}

/// A surface taken from the pool, given back when dropped.
pub(crate) struct PooledCloud<'a> {
    cloud: Surface,
    pool: &'a Pool<Surface>,
}

impl std::ops::Deref for PooledCloud<'_> {
    type Target = Surface;
    fn deref(&self) -> &Surface {
        &self.cloud
    }
}

impl std::ops::DerefMut for PooledCloud<'_> {
    fn deref_mut(&mut self) -> &mut Surface {
        &mut self.cloud
    }
}

impl Drop for PooledCloud<'_> {
    fn drop(&mut self) {
        let empty = Surface::Points(crate::splat::PointCloud::default());
        self.pool.put(std::mem::replace(&mut self.cloud, empty));
    }
}
