//! The one-channel, uncompressed TIFF that lerobot 0.6 stores depth images as (PIL's
//! `Image.save(..., compression="raw")` of a uint16 `I;16` or float32 `F` array, embedded in the
//! data parquet). Baseline TIFF only: the first image, one sample a pixel, 16-bit unsigned or
//! 32-bit float samples, no compression, strips in order; anything else is refused by name.
//! Every offset is bounds-checked, and an image larger than its camera is refused from its
//! header, before any pixel is allocated.

/// The samples of a one-channel TIFF.
#[derive(Clone, Debug, PartialEq)]
pub enum GraySamples {
    /// 16-bit unsigned samples (lerobot: millimetres, `depth_unit` "mm").
    U16(Vec<u16>),
    /// 32-bit float samples (lerobot: metres, `depth_unit` "m").
    F32(Vec<f32>),
}

/// A decoded one-channel TIFF, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct GrayTiff {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// `width · height` samples.
    pub samples: GraySamples,
}

/// Whether `bytes` start like a TIFF file.
pub fn is_tiff(bytes: &[u8]) -> bool {
    bytes.starts_with(b"II*\0") || bytes.starts_with(b"MM\0*")
}

struct Reader<'a> {
    bytes: &'a [u8],
    little: bool,
}

impl Reader<'_> {
    fn take<const N: usize>(&self, at: usize) -> Result<[u8; N], String> {
        at.checked_add(N)
            .and_then(|end| self.bytes.get(at..end))
            .and_then(|s| s.try_into().ok())
            .ok_or_else(|| format!("TIFF is cut short (needs bytes {at}..{})", at + N))
    }
    fn u16(&self, at: usize) -> Result<u16, String> {
        let b = self.take::<2>(at)?;
        Ok(if self.little {
            u16::from_le_bytes(b)
        } else {
            u16::from_be_bytes(b)
        })
    }
    fn u32(&self, at: usize) -> Result<u32, String> {
        let b = self.take::<4>(at)?;
        Ok(if self.little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    /// The values of the IFD entry at `at` (SHORT or LONG).
    fn values(&self, at: usize) -> Result<(u16, Vec<u32>), String> {
        let tag = self.u16(at)?;
        let kind = self.u16(at + 2)?;
        let count = self.u32(at + 4)? as usize;
        let size = match kind {
            3 => 2,
            4 => 4,
            _ => return Ok((tag, Vec::new())), // a tag of another type: not one we read
        };
        if count > self.bytes.len() {
            return Err(format!("TIFF tag {tag} claims {count} values"));
        }
        let start = if count * size <= 4 {
            at + 8
        } else {
            self.u32(at + 8)? as usize
        };
        (0..count)
            .map(|i| {
                let p = start + i * size;
                if size == 2 {
                    self.u16(p).map(u32::from)
                } else {
                    self.u32(p)
                }
            })
            .collect::<Result<Vec<_>, _>>()
            .map(|v| (tag, v))
    }
}

/// Decodes a one-channel uncompressed TIFF of at most `max_width`×`max_height`.
pub fn decode_gray_tiff(bytes: &[u8], max_width: u32, max_height: u32) -> Result<GrayTiff, String> {
    let little = match bytes.get(..4) {
        Some(b"II*\0") => true,
        Some(b"MM\0*") => false,
        _ => return Err("not a TIFF file".into()),
    };
    let r = Reader { bytes, little };
    let ifd = r.u32(4)? as usize;
    let entries = usize::from(r.u16(ifd)?);
    let (mut width, mut height, mut bits, mut format) = (None, None, 1u32, 1u32);
    let (mut compression, mut channels) = (1u32, 1u32);
    let (mut offsets, mut counts) = (Vec::new(), Vec::new());
    for i in 0..entries {
        let (tag, v) = r.values(ifd + 2 + 12 * i)?;
        let first = v.first().copied();
        match (tag, first) {
            (256, Some(x)) => width = Some(x),
            (257, Some(x)) => height = Some(x),
            (258, Some(x)) => bits = x,
            (259, Some(x)) => compression = x,
            (277, Some(x)) => channels = x,
            (339, Some(x)) => format = x,
            (273, _) => offsets = v,
            (279, _) => counts = v,
            _ => {}
        }
    }
    let (Some(w), Some(h)) = (width, height) else {
        return Err("TIFF has no image width or height".into());
    };
    if w > max_width || h > max_height {
        return Err(format!(
            "depth image is {w}x{h}, larger than its camera's {max_width}x{max_height} (refused before decoding)"
        ));
    }
    if compression != 1 || channels != 1 {
        return Err(format!(
            "TIFF with compression {compression} and {channels} samples a pixel; only uncompressed one-channel depth (lerobot's) is read"
        ));
    }
    let sample = match (bits, format) {
        (16, 1) => 2,
        (32, 3) => 4,
        _ => {
            return Err(format!(
                "TIFF samples are {bits}-bit of sample format {format}; depth must be 16-bit unsigned or 32-bit float"
            ));
        }
    };
    if offsets.len() != counts.len() || offsets.is_empty() {
        return Err("TIFF strip offsets and byte counts do not match".into());
    }
    let want = w as usize * h as usize * sample;
    let mut data = Vec::with_capacity(want);
    for (&o, &c) in offsets.iter().zip(&counts) {
        let (o, c) = (o as usize, c as usize);
        let strip = o
            .checked_add(c)
            .and_then(|end| bytes.get(o..end))
            .ok_or_else(|| format!("TIFF strip at {o} of {c} bytes is past the file's end"))?;
        data.extend_from_slice(&strip[..c.min(want - data.len())]);
        if data.len() == want {
            break;
        }
    }
    if data.len() != want {
        return Err(format!(
            "TIFF strips hold {} bytes, not the {want} of a {w}x{h} image",
            data.len()
        ));
    }
    let samples = samples_of(&data, sample == 2, little);
    Ok(GrayTiff {
        width: w,
        height: h,
        samples,
    })
}

/// The samples of `data`: 16-bit unsigned (`u16s`) or 32-bit float, in the file's byte order.
fn samples_of(data: &[u8], u16s: bool, little: bool) -> GraySamples {
    if u16s {
        GraySamples::U16(
            data.chunks_exact(2)
                .map(|c| {
                    let b = [c[0], c[1]];
                    if little {
                        u16::from_le_bytes(b)
                    } else {
                        u16::from_be_bytes(b)
                    }
                })
                .collect(),
        )
    } else {
        GraySamples::F32(
            data.chunks_exact(4)
                .map(|c| {
                    let b = [c[0], c[1], c[2], c[3]];
                    if little {
                        f32::from_le_bytes(b)
                    } else {
                        f32::from_be_bytes(b)
                    }
                })
                .collect(),
        )
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A little-endian uncompressed TIFF as PIL writes one (one strip).
    /// A one-strip, uncompressed, one-channel little-endian TIFF of `data` (tests elsewhere in
    /// the input module use it too).
    pub(crate) fn tiff(w: u16, h: u16, bits: u16, format: u16, data: &[u8]) -> Vec<u8> {
        let mut b = b"II*\0".to_vec();
        b.extend(8u32.to_le_bytes());
        let tags: [(u16, u16, u32); 8] = [
            (256, 3, u32::from(w)),
            (257, 3, u32::from(h)),
            (258, 3, u32::from(bits)),
            (259, 3, 1),
            (273, 4, 8 + 2 + 8 * 12 + 4),
            (277, 3, 1),
            (279, 4, data.len() as u32),
            (339, 3, u32::from(format)),
        ];
        b.extend((tags.len() as u16).to_le_bytes());
        for (tag, kind, v) in tags {
            b.extend(tag.to_le_bytes());
            b.extend(kind.to_le_bytes());
            b.extend(1u32.to_le_bytes());
            b.extend(v.to_le_bytes());
        }
        b.extend(0u32.to_le_bytes());
        b.extend(data);
        b
    }

    #[test]
    fn reads_u16_and_f32() {
        let data: Vec<u8> = [1u16, 2, 3, 65535]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let t = decode_gray_tiff(&tiff(2, 2, 16, 1, &data), 2, 2).unwrap();
        assert_eq!(t.samples, GraySamples::U16(vec![1, 2, 3, 65535]));
        let data: Vec<u8> = [0.5f32, 1.5].iter().flat_map(|v| v.to_le_bytes()).collect();
        let t = decode_gray_tiff(&tiff(2, 1, 32, 3, &data), 2, 2).unwrap();
        assert_eq!((t.width, t.height), (2, 1));
        assert_eq!(t.samples, GraySamples::F32(vec![0.5, 1.5]));
    }

    #[test]
    fn refuses_what_it_does_not_read() {
        let data = [0u8; 8];
        assert!(
            decode_gray_tiff(&tiff(2, 2, 16, 1, &data), 1, 2)
                .unwrap_err()
                .contains("larger than its camera")
        );
        assert!(decode_gray_tiff(&tiff(2, 2, 8, 1, &data), 2, 2).is_err());
        assert!(decode_gray_tiff(&tiff(2, 2, 16, 1, &data[..6]), 2, 2).is_err());
        let mut cut = tiff(2, 2, 16, 1, &data);
        cut.truncate(40);
        assert!(decode_gray_tiff(&cut, 2, 2).is_err());
        assert!(decode_gray_tiff(b"\x89PNG", 2, 2).is_err());
    }
}
