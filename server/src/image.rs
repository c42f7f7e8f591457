//! Decoding the frames clients send: PNG, JPEG or raw RGB8, base64 in JSON or bytes in a
//! multipart upload. The declared size must match the image.

use crate::error::ApiError;
use base64::Engine as _;

/// An RGB8 frame, `height x width x 3`.
pub struct Rgb {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

const MAX_SIDE: usize = pthink_sim::map::MAX_PNG_SIDE as usize;

pub fn decode_base64(data: &str) -> Result<Vec<u8>, ApiError> {
    base64::engine::general_purpose::STANDARD
        .decode(data.trim())
        .map_err(|e| {
            ApiError::bad_request("bad_base64", format!("image.data is not valid base64: {e}"))
        })
}

/// Decodes `bytes` in `format` ("png", "jpeg" or "rgb8"); `declared` is the (width, height)
/// the client stated, required for rgb8 and checked for the others.
pub fn decode(
    format: &str,
    bytes: &[u8],
    declared: Option<(usize, usize)>,
) -> Result<Rgb, ApiError> {
    let img = match format {
        "rgb8" => {
            let (w, h) = declared.ok_or_else(|| {
                ApiError::bad_request("bad_image", "rgb8 images need width and height")
            })?;
            if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
                return Err(ApiError::bad_request(
                    "bad_image",
                    format!("{w}x{h} is not a usable frame size"),
                ));
            }
            if bytes.len() != w * h * 3 {
                return Err(ApiError::bad_request(
                    "bad_image",
                    format!(
                        "rgb8 {w}x{h} needs {} bytes, got {}",
                        w * h * 3,
                        bytes.len()
                    ),
                ));
            }
            Rgb {
                width: w,
                height: h,
                data: bytes.to_vec(),
            }
        }
        "png" => decode_png(bytes)?,
        "jpeg" | "jpg" => decode_jpeg(bytes)?,
        other => {
            return Err(ApiError::bad_request(
                "bad_image",
                format!("image.format `{other}` is not one of png, jpeg, rgb8"),
            ))
        }
    };
    if let Some((w, h)) = declared {
        if (w, h) != (img.width, img.height) {
            return Err(ApiError::bad_request(
                "bad_image",
                format!(
                    "declared {w}x{h} but the image is {}x{}",
                    img.width, img.height
                ),
            ));
        }
    }
    Ok(img)
}

/// Guesses the format of uploaded bytes from their magic number.
pub fn sniff(bytes: &[u8]) -> Option<&'static str> {
    if bytes.starts_with(&[0x89, b'P', b'N', b'G']) {
        Some("png")
    } else if bytes.starts_with(&[0xFF, 0xD8]) {
        Some("jpeg")
    } else {
        None
    }
}

/// PNG through the sim's decoder (the one the trainer reads frames with), which checks the
/// size before it allocates.
fn decode_png(bytes: &[u8]) -> Result<Rgb, ApiError> {
    let frame = pthink_sim::map::decode_png(bytes).map_err(|e| match e {
        pthink_sim::SimError::Image(m) => ApiError::bad_request("bad_image", m),
        other => ApiError::bad_request("bad_image", other.to_string()),
    })?;
    Ok(Rgb {
        width: frame.width as usize,
        height: frame.height as usize,
        data: frame.data,
    })
}

fn decode_jpeg(bytes: &[u8]) -> Result<Rgb, ApiError> {
    let bad = |m: String| ApiError::bad_request("bad_image", format!("JPEG: {m}"));
    let mut dec = jpeg_decoder::Decoder::new(std::io::Cursor::new(bytes));
    // The header first: the size is checked before the pixels are allocated.
    dec.read_info().map_err(|e| bad(e.to_string()))?;
    let info = dec
        .info()
        .ok_or_else(|| bad("no image information".into()))?;
    let (w, h) = (info.width as usize, info.height as usize);
    if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
        return Err(bad(format!(
            "{w}x{h} is not a usable frame size (1 to {MAX_SIDE} a side)"
        )));
    }
    let pixels = dec.decode().map_err(|e| bad(e.to_string()))?;
    let data = match info.pixel_format {
        jpeg_decoder::PixelFormat::RGB24 => pixels,
        jpeg_decoder::PixelFormat::L8 => pixels.iter().flat_map(|&g| [g, g, g]).collect(),
        other => {
            return Err(bad(format!(
                "pixel format {other:?} (need RGB or grayscale)"
            )))
        }
    };
    Ok(Rgb {
        width: w,
        height: h,
        data,
    })
}
