//! Camera images: decode what a client sent, resize with padding to the model's resolution the way
//! openpi does, and scale to the model's `[-1, 1]` CHW layout.

use std::io::Cursor;

use image::{ImageFormat, ImageReader, Limits};

/// Re-exported so callers can name it as `preprocess::image::RgbImage`, where a bare `image::`
/// path would be ambiguous between this module and the crate.
pub use ::image::RgbImage;

use super::error::PreprocessError;

/// Largest accepted side, raw or encoded. Far above any camera a policy sees (openpi clients send
/// 224x224), small enough that a hostile request cannot make us allocate gigabytes.
pub const MAX_IMAGE_SIDE: u32 = 4096;

/// One camera view as a client sent it.
#[derive(Clone, Debug)]
pub enum ImageData {
    /// Row-major uint8 RGB, `height x width x 3`.
    Raw {
        /// Rows, 1..=[`MAX_IMAGE_SIDE`].
        height: u32,
        /// Columns, 1..=[`MAX_IMAGE_SIDE`].
        width: u32,
        /// Exactly `height * width * 3` bytes.
        data: Vec<u8>,
    },
    /// JPEG or PNG file bytes.
    Encoded(Vec<u8>),
}

/// Turn one client image into RGB8, rejecting anything malformed with a message naming `camera`.
pub fn decode(img: &ImageData, camera: &str) -> Result<RgbImage, PreprocessError> {
    match img {
        ImageData::Raw {
            height,
            width,
            data,
        } => decode_raw(*height, *width, data, camera),
        ImageData::Encoded(bytes) => decode_encoded(bytes, camera),
    }
}

fn check_side(camera: &str, what: &str, value: u32) -> Result<(), PreprocessError> {
    if value == 0 {
        return Err(PreprocessError::new(format!(
            "camera `{camera}`: image {what} is 0; expected 1..={MAX_IMAGE_SIDE}"
        )));
    }
    if value > MAX_IMAGE_SIDE {
        return Err(PreprocessError::new(format!(
            "camera `{camera}`: image {what} {value} exceeds the maximum of {MAX_IMAGE_SIDE}"
        )));
    }
    Ok(())
}

fn decode_raw(
    height: u32,
    width: u32,
    data: &[u8],
    camera: &str,
) -> Result<RgbImage, PreprocessError> {
    check_side(camera, "height", height)?;
    check_side(camera, "width", width)?;
    // Both sides are <= 4096, so this cannot overflow usize even on 32-bit targets.
    let expected = height as usize * width as usize * 3;
    if data.len() != expected {
        return Err(PreprocessError::new(format!(
            "camera `{camera}`: raw RGB image of {height}x{width}x3 needs {expected} bytes, found {}",
            data.len()
        )));
    }
    RgbImage::from_raw(width, height, data.to_vec()).ok_or_else(|| {
        PreprocessError::new(format!(
            "camera `{camera}`: raw buffer does not fit {height}x{width}x3"
        ))
    })
}

fn decode_encoded(bytes: &[u8], camera: &str) -> Result<RgbImage, PreprocessError> {
    if bytes.is_empty() {
        return Err(PreprocessError::new(format!(
            "camera `{camera}`: encoded image is empty; expected JPEG or PNG bytes"
        )));
    }
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| PreprocessError::new(format!("camera `{camera}`: cannot read image: {e}")))?;
    match reader.format() {
        Some(ImageFormat::Jpeg) | Some(ImageFormat::Png) => {}
        Some(other) => {
            return Err(PreprocessError::new(format!(
                "camera `{camera}`: image format {other:?} is not supported; expected JPEG or PNG"
            )))
        }
        None => {
            return Err(PreprocessError::new(format!(
                "camera `{camera}`: {} bytes are neither JPEG nor PNG (unrecognised header)",
                bytes.len()
            )))
        }
    }
    if let Some(why) = incomplete(bytes) {
        return Err(PreprocessError::new(format!(
            "camera `{camera}`: {why} (truncated file?)"
        )));
    }
    // The decoder checks the header against these limits before allocating, which stops
    // decompression bombs (a tiny PNG claiming 60000x60000 pixels).
    let mut reader = reader;
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(256 * 1024 * 1024);
    reader.limits(limits);
    let decoded = reader.decode().map_err(|e| {
        PreprocessError::new(format!(
            "camera `{camera}`: cannot decode image ({} bytes): {e}",
            bytes.len()
        ))
    })?;
    check_side(camera, "height", decoded.height())?;
    check_side(camera, "width", decoded.width())?;
    // Grey, grey+alpha, RGBA and 16-bit images become RGB8; alpha is dropped, not composited,
    // as `np.asarray(PIL.Image.convert("RGB"))` would do on the client.
    Ok(decoded.to_rgb8())
}

/// Why encoded bytes are not a complete JPEG or PNG file, if they are not: a JPEG must reach
/// its end-of-image marker, a PNG its IEND chunk. Decoders fill a truncated image with grey
/// (JPEG) or stop early without an error, and the robot would act on half a picture. Bytes that
/// are neither format are left to the decoder to refuse. Data after the end marker is allowed
/// (some cameras append it).
pub fn incomplete(bytes: &[u8]) -> Option<&'static str> {
    const PNG: &[u8] = &[0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];
    if bytes.starts_with(&[0xFF, 0xD8]) {
        (!jpeg_complete(bytes)).then_some("the JPEG data ends before its end-of-image marker")
    } else if bytes.starts_with(PNG) {
        (!png_complete(bytes)).then_some("the PNG data ends before its IEND chunk")
    } else {
        None
    }
}

/// Walks the JPEG's marker segments (and the entropy-coded data after each start-of-scan) to the
/// end-of-image marker. Segment lengths are followed, so an end marker inside an embedded
/// thumbnail does not count.
fn jpeg_complete(b: &[u8]) -> bool {
    let mut i = 2;
    loop {
        if b.get(i) != Some(&0xFF) {
            return false;
        }
        while b.get(i) == Some(&0xFF) {
            i += 1;
        }
        let Some(&marker) = b.get(i) else {
            return false;
        };
        i += 1;
        match marker {
            0xD9 => return true,
            // Markers without a length: restart markers and TEM.
            0xD0..=0xD7 | 0x01 => continue,
            _ => {}
        }
        let Some(len) = b
            .get(i..i + 2)
            .map(|l| u16::from_be_bytes([l[0], l[1]]) as usize)
        else {
            return false;
        };
        if len < 2 || i + len > b.len() {
            return false;
        }
        i += len;
        if marker == 0xDA {
            // Entropy-coded data: 0xFF is followed by 0x00 (a stuffed byte), a restart marker or
            // fill bytes; anything else is the next marker.
            loop {
                let Some(k) = b[i..].iter().position(|&x| x == 0xFF) else {
                    return false;
                };
                i += k;
                match b.get(i + 1) {
                    None => return false,
                    Some(0x00) | Some(0xD0..=0xD7) => i += 2,
                    Some(0xFF) => i += 1,
                    Some(_) => break,
                }
            }
        }
    }
}

/// Walks the PNG's chunks (length, type, data, CRC) to IEND.
fn png_complete(b: &[u8]) -> bool {
    let mut i = 8;
    loop {
        let Some(head) = b.get(i..i + 8) else {
            return false;
        };
        let len = u32::from_be_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let Some(end) = i.checked_add(12).and_then(|e| e.checked_add(len)) else {
            return false;
        };
        if end > b.len() {
            return false;
        }
        if &head[4..8] == b"IEND" {
            return true;
        }
        i = end;
    }
}

/// The size openpi's `resize_with_pad` scales the content to, and the top-left paste offset.
///
/// Follows `openpi_client/image_tools._resize_with_pad_pil` operation by operation, in f64 like
/// Python floats: `ratio = max(w/W, h/H)`, sides truncated with `int(side / ratio)`, offsets
/// `max(0, int((target - side) / 2))`. One deliberate difference: PIL cannot resize to a side of 0,
/// which `int()` yields for extreme aspect ratios (a 1x4096 strip); we keep at least one pixel.
pub fn resize_with_pad_geometry(
    cur_height: u32,
    cur_width: u32,
    height: u32,
    width: u32,
) -> (u32, u32, u32, u32) {
    let ratio = f64::max(
        cur_width as f64 / width as f64,
        cur_height as f64 / height as f64,
    );
    let resized_height = ((cur_height as f64 / ratio) as u32).clamp(1, height);
    let resized_width = ((cur_width as f64 / ratio) as u32).clamp(1, width);
    let pad_height = ((height - resized_height) as f64 / 2.0) as u32;
    let pad_width = ((width - resized_width) as f64 / 2.0) as u32;
    (resized_height, resized_width, pad_height, pad_width)
}

/// Resize keeping the aspect ratio, then pad with black to `height x width`, content centred;
/// openpi's `resize_with_pad` with PIL's BILINEAR filter. An image already of that size is
/// returned unchanged (openpi returns it as is, without resampling).
///
/// Resampling: PIL's BILINEAR is a triangle kernel whose support is widened by the scale factor
/// when downscaling (antialiased), with sample centres at `(i + 0.5) * scale` and the window
/// clipped and renormalised at the borders. `image`'s `FilterType::Triangle` (which
/// `resample::resize_triangle` reproduces byte for byte, faster) is the same kernel,
/// the same scaled support, the same centres and the same border renormalisation, so the weights
/// agree. They differ only in arithmetic: PIL runs the horizontal pass first with 22-bit
/// fixed-point weights and rounds the intermediate to uint8; `image` runs the vertical pass first
/// in f32 and rounds once at the end. Pixel values may therefore differ by about one grey level.
///
/// LeRobot's pi0.5 (and openpi's PyTorch model) resize inside the model instead, with
/// `F.interpolate(mode="bilinear", align_corners=False)`: the same geometry and centred black
/// padding, but NOT antialiased (2-tap bilinear at any scale) and on float images without
/// rounding. Only images that are not already at the model size are affected; openpi's clients
/// send 224x224 resized with PIL, which this function reproduces.
pub fn resize_with_pad(img: &RgbImage, height: u32, width: u32) -> RgbImage {
    let (cur_width, cur_height) = img.dimensions();
    if (cur_height, cur_width) == (height, width) {
        return img.clone();
    }
    if height == 0 || width == 0 || cur_height == 0 || cur_width == 0 {
        return RgbImage::new(width, height);
    }
    let (rh, rw, top, left) = resize_with_pad_geometry(cur_height, cur_width, height, width);
    let resized = super::resample::resize_triangle(img, rw, rh);
    let mut out = RgbImage::new(width, height); // zero-initialised: black padding
    image::imageops::replace(&mut out, &resized, left as i64, top as i64);
    out
}

/// CHW f32 in `[-1, 1]`: `x / 255 * 2 - 1`, the scaling openpi applies to uint8 images.
pub fn to_chw_unit(img: &RgbImage) -> Vec<f32> {
    let (w, h) = img.dimensions();
    let plane = w as usize * h as usize;
    let mut out = vec![0f32; plane * 3];
    for (i, px) in img.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + i] = px.0[c] as f32 / 255.0 * 2.0 - 1.0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    fn gradient(width: u32, height: u32) -> RgbImage {
        RgbImage::from_fn(width, height, |x, y| {
            Rgb([(x * 7 % 256) as u8, (y * 5 % 256) as u8, 200])
        })
    }

    #[test]
    fn raw_image_round_trips() {
        let img = gradient(5, 3);
        let raw = ImageData::Raw {
            height: 3,
            width: 5,
            data: img.as_raw().clone(),
        };
        assert_eq!(decode(&raw, "base_0_rgb").unwrap(), img);
    }

    #[test]
    fn raw_wrong_length_names_camera_and_sizes() {
        let raw = ImageData::Raw {
            height: 2,
            width: 3,
            data: vec![0; 17],
        };
        let e = decode(&raw, "left_wrist_0_rgb").unwrap_err().to_string();
        assert!(e.contains("left_wrist_0_rgb"), "{e}");
        assert!(e.contains("18") && e.contains("17"), "{e}");
    }

    #[test]
    fn raw_zero_and_huge_sizes_are_rejected() {
        let zero_h = ImageData::Raw {
            height: 0,
            width: 3,
            data: vec![],
        };
        let e = decode(&zero_h, "cam").unwrap_err().to_string();
        assert!(e.contains("height is 0"), "{e}");
        let zero_w = ImageData::Raw {
            height: 3,
            width: 0,
            data: vec![],
        };
        assert!(decode(&zero_w, "cam")
            .unwrap_err()
            .to_string()
            .contains("width is 0"));
        let huge = ImageData::Raw {
            height: 5000,
            width: 1,
            data: vec![0; 15000],
        };
        let e = decode(&huge, "cam").unwrap_err().to_string();
        assert!(e.contains("5000") && e.contains("4096"), "{e}");
    }

    #[test]
    fn png_round_trip_is_lossless() {
        let img = gradient(9, 4);
        let mut bytes = Vec::new();
        img.write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
            .unwrap();
        let back = decode(&ImageData::Encoded(bytes), "base_0_rgb").unwrap();
        assert_eq!(back, img);
    }

    #[test]
    fn grey_png_becomes_rgb() {
        let grey = image::GrayImage::from_fn(3, 2, |x, y| image::Luma([(x * 40 + y) as u8]));
        let mut bytes = Vec::new();
        grey.write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
            .unwrap();
        let back = decode(&ImageData::Encoded(bytes), "cam").unwrap();
        assert_eq!(back.dimensions(), (3, 2));
        assert_eq!(back.get_pixel(2, 1).0, [81, 81, 81]);
    }

    #[test]
    fn jpeg_decodes_approximately() {
        let img = RgbImage::from_pixel(16, 8, Rgb([120, 60, 30]));
        let mut bytes = Vec::new();
        img.write_to(&mut Cursor::new(&mut bytes), ImageFormat::Jpeg)
            .unwrap();
        let back = decode(&ImageData::Encoded(bytes), "cam").unwrap();
        assert_eq!(back.dimensions(), (16, 8));
        for (a, b) in back.as_raw().iter().zip(img.as_raw()) {
            assert!((*a as i32 - *b as i32).abs() <= 4, "{a} vs {b}");
        }
    }

    #[test]
    fn truncated_jpeg_is_an_error_naming_the_camera() {
        let img = gradient(32, 32);
        let mut bytes = Vec::new();
        img.write_to(&mut Cursor::new(&mut bytes), ImageFormat::Jpeg)
            .unwrap();
        bytes.truncate(40); // keeps the JPEG magic, loses the scan
        let e = decode(&ImageData::Encoded(bytes), "base_0_rgb")
            .unwrap_err()
            .to_string();
        assert!(e.contains("base_0_rgb") && e.contains("truncated"), "{e}");
    }

    fn encoded(img: &RgbImage, format: ImageFormat) -> Vec<u8> {
        let mut bytes = Vec::new();
        img.write_to(&mut Cursor::new(&mut bytes), format).unwrap();
        bytes
    }

    #[test]
    fn every_truncation_of_a_jpeg_or_png_is_refused() {
        // A JPEG cut in half still decodes (the decoder fills the rest with grey): the check on
        // the end marker is what refuses it, at every cut point.
        let img = gradient(48, 40);
        for format in [ImageFormat::Jpeg, ImageFormat::Png] {
            let full = encoded(&img, format);
            assert!(incomplete(&full).is_none(), "{format:?}");
            assert!(decode(&ImageData::Encoded(full.clone()), "cam").is_ok());
            for cut in 2..full.len() {
                let e = decode(&ImageData::Encoded(full[..cut].to_vec()), "cam");
                assert!(
                    e.is_err(),
                    "{format:?} cut to {cut} of {} decoded",
                    full.len()
                );
            }
            assert!(incomplete(&full[..full.len() / 2]).is_some(), "{format:?}");
            // Bytes after the end marker are allowed (some cameras append them).
            let mut padded = full.clone();
            padded.extend_from_slice(&[0, 0, 0xFF, 0xD9, 1, 2]);
            assert!(incomplete(&padded).is_none(), "{format:?}");
        }
    }

    #[test]
    fn a_thumbnail_end_marker_inside_a_segment_does_not_count() {
        let full = encoded(&gradient(24, 24), ImageFormat::Jpeg);
        // An APP1 segment holding FF D9 (as an embedded thumbnail would), right after SOI.
        let mut app1 = vec![0xFF, 0xE1, 0x00, 0x08, 0xFF, 0xD8, 0xFF, 0xD9, 0x00, 0x00];
        let mut with_thumb = full[..2].to_vec();
        with_thumb.append(&mut app1);
        with_thumb.extend_from_slice(&full[2..]);
        assert!(incomplete(&with_thumb).is_none());
        // Cut inside the scan, after the thumbnail's end marker: still truncated.
        assert!(incomplete(&with_thumb[..with_thumb.len() - 30]).is_some());
    }

    #[test]
    fn garbage_and_empty_bytes_are_errors() {
        let e = decode(&ImageData::Encoded(b"not an image at all".to_vec()), "cam")
            .unwrap_err()
            .to_string();
        assert!(e.contains("neither JPEG nor PNG"), "{e}");
        let e = decode(&ImageData::Encoded(vec![]), "cam")
            .unwrap_err()
            .to_string();
        assert!(e.contains("empty"), "{e}");
    }

    #[test]
    fn png_bomb_header_is_rejected_by_limits() {
        // A valid 1x1 PNG whose IHDR is then patched to claim 5000x5000.
        let mut bytes = Vec::new();
        RgbImage::new(1, 1)
            .write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
            .unwrap();
        bytes[16..20].copy_from_slice(&5000u32.to_be_bytes());
        bytes[20..24].copy_from_slice(&5000u32.to_be_bytes());
        // Recompute the IHDR CRC (over type + data, bytes 12..29) so only the size is wrong.
        let crc = crc32(&bytes[12..29]);
        bytes[29..33].copy_from_slice(&crc.to_be_bytes());
        let e = decode(&ImageData::Encoded(bytes), "cam")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cam") && e.to_lowercase().contains("limit"),
            "{e}"
        );
    }

    fn crc32(data: &[u8]) -> u32 {
        let mut crc = 0xffff_ffffu32;
        for &b in data {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 == 1 {
                    (crc >> 1) ^ 0xedb8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }

    #[test]
    fn geometry_matches_openpi_rounding() {
        // (cur_h, cur_w, h, w) -> (resized_h, resized_w, top, left), the right-hand sides printed
        // by running openpi's `_resize_with_pad_pil` arithmetic in CPython.
        let cases = [
            ((480, 640, 224, 224), (168, 224, 28, 0)),
            ((300, 100, 224, 224), (224, 74, 0, 75)),
            ((307, 100, 224, 224), (224, 72, 0, 76)),
            ((10, 20, 224, 224), (112, 224, 56, 0)),
            ((720, 1280, 224, 224), (126, 224, 49, 0)),
            ((333, 1000, 224, 224), (74, 224, 75, 0)),
            ((481, 1001, 224, 224), (107, 224, 58, 0)),
        ];
        for ((ch, cw, h, w), want) in cases {
            assert_eq!(resize_with_pad_geometry(ch, cw, h, w), want, "{ch}x{cw}");
        }
        // openpi would ask PIL for a 0-pixel side here; we keep one row.
        assert_eq!(
            resize_with_pad_geometry(1, 4096, 224, 224),
            (1, 224, 111, 0)
        );
    }

    #[test]
    fn resize_with_pad_non_square_centres_content_on_black() {
        let img = RgbImage::from_pixel(40, 20, Rgb([200, 100, 50])); // w 40, h 20
        let out = resize_with_pad(&img, 16, 16);
        assert_eq!(out.dimensions(), (16, 16));
        // Content 16 wide x 8 high, pasted at row 4.
        for y in 0..16 {
            for x in 0..16 {
                let px = out.get_pixel(x, y).0;
                if (4..12).contains(&y) {
                    assert_eq!(px, [200, 100, 50], "content at ({x},{y})");
                } else {
                    assert_eq!(px, [0, 0, 0], "padding at ({x},{y})");
                }
            }
        }
    }

    #[test]
    fn resize_downscale_uses_scaled_support_like_pil() {
        // 8x4 -> 2x1 is a 4x downscale. PIL's antialiased BILINEAR weights pixel j of output 0 by
        // 1 - |j + 0.5 - 2| / 4 over j in 0..6 (sum 3.5), so a lone white column 5 contributes
        // 255 * 0.125 / 3.5 = 9.1 to output 0 and 255 * 0.875 / 3.5 = 63.75 to output 1. A
        // plain 2-tap bilinear sample would read columns 1-2 and 5-6 only: 0 and 127.5.
        let img = RgbImage::from_fn(
            8,
            4,
            |x, _| if x == 5 { Rgb([255; 3]) } else { Rgb([0; 3]) },
        );
        let out = resize_with_pad(&img, 1, 2);
        assert_eq!(out.dimensions(), (2, 1));
        assert_eq!(out.get_pixel(0, 0).0, [9; 3]);
        assert_eq!(out.get_pixel(1, 0).0, [64; 3]);
    }

    #[test]
    fn resize_same_size_is_identity() {
        let img = gradient(7, 5);
        assert_eq!(resize_with_pad(&img, 5, 7), img);
    }

    #[test]
    fn chw_scaling_and_layout() {
        let mut img = RgbImage::new(2, 1);
        img.put_pixel(0, 0, Rgb([0, 255, 51]));
        img.put_pixel(1, 0, Rgb([255, 0, 102]));
        let v = to_chw_unit(&img);
        assert_eq!(v.len(), 6);
        let expect = [
            -1.0,
            1.0,
            1.0,
            -1.0,
            51.0 / 255.0 * 2.0 - 1.0,
            102.0 / 255.0 * 2.0 - 1.0,
        ];
        for (a, b) in v.iter().zip(expect) {
            assert!((a - b).abs() < 1e-6, "{v:?}");
        }
    }
}
