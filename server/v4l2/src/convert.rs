//! Pixel conversion of captured buffers to tightly packed 8-bit grey (pure functions).

use crate::format::PixelFormat;

/// Why a captured buffer could not be turned into a grey frame.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConvertError {
    /// The buffer holds fewer bytes than the format and size need.
    #[error(
        "{format:?} buffer of {got} bytes, {expected} needed for {width}x{height} (stride {stride})"
    )]
    TooShort {
        /// The buffer's pixel format.
        format: PixelFormat,
        /// Bytes received.
        got: usize,
        /// Bytes needed.
        expected: usize,
        /// Frame width, pixels.
        width: u32,
        /// Frame height, pixels.
        height: u32,
        /// Bytes per row.
        stride: usize,
    },
    /// The JPEG did not decode.
    #[error("MJPEG frame does not decode: {0}")]
    Jpeg(String),
    /// The JPEG decoded to another size than negotiated.
    #[error("MJPEG frame is {got_width}x{got_height}, {width}x{height} negotiated")]
    WrongSize {
        /// Decoded width, pixels.
        got_width: u32,
        /// Decoded height, pixels.
        got_height: u32,
        /// Negotiated width, pixels.
        width: u32,
        /// Negotiated height, pixels.
        height: u32,
    },
}

/// Converts one captured buffer to `width * height` grey bytes, row-major.
///
/// `stride` is the driver's bytes per row (`bytesperline`); 0 means tightly packed. It is
/// ignored for MJPEG.
pub fn to_grey(
    format: PixelFormat,
    data: &[u8],
    width: u32,
    height: u32,
    stride: usize,
) -> Result<Vec<u8>, ConvertError> {
    match format {
        PixelFormat::Grey => pick_rows(format, data, width, height, stride, 1, |row, out| {
            out.extend_from_slice(row)
        }),
        PixelFormat::Yuyv => pick_rows(format, data, width, height, stride, 2, |row, out| {
            // Y0 U Y1 V: the grey level of every pixel is its Y byte, at even offsets.
            out.extend(row.chunks_exact(2).map(|pair| pair[0]))
        }),
        PixelFormat::Mjpeg => grey_from_jpeg(data, width, height),
    }
}

fn pick_rows(
    format: PixelFormat,
    data: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    bytes_per_pixel: usize,
    mut pick: impl FnMut(&[u8], &mut Vec<u8>),
) -> Result<Vec<u8>, ConvertError> {
    let row_bytes = width as usize * bytes_per_pixel;
    let stride = if stride == 0 { row_bytes } else { stride };
    let rows = height as usize;
    // The last row need not carry the stride's padding.
    let expected = if rows == 0 {
        0
    } else {
        stride * (rows - 1) + row_bytes
    };
    if stride < row_bytes || data.len() < expected {
        return Err(ConvertError::TooShort {
            format,
            got: data.len(),
            expected,
            width,
            height,
            stride,
        });
    }
    let mut grey = Vec::with_capacity(width as usize * rows);
    for row in 0..rows {
        let start = row * stride;
        pick(&data[start..start + row_bytes], &mut grey);
    }
    Ok(grey)
}

/// Whether a JPEG defines Huffman tables (a DHT segment before the scan). UVC bridges may
/// send "MJPEG" frames without them, relying on the standard tables of JPEG Annex K.
fn has_huffman_tables(data: &[u8]) -> bool {
    // SOI, then segments `FF marker length(2, big endian, counting itself)` up to SOS.
    let mut offset = 2;
    while offset + 4 <= data.len() {
        if data[offset] != 0xFF {
            return false;
        }
        match data[offset + 1] {
            0xC4 => return true,
            0xDA => return false,
            // Fill bytes before a marker.
            0xFF => offset += 1,
            _ => {
                let length = usize::from(u16::from_be_bytes([data[offset + 2], data[offset + 3]]));
                offset += 2 + length;
            }
        }
    }
    false
}

/// An `APP0 AVI1` segment: zune-jpeg then fills in the standard tables that are missing.
const AVI1_SEGMENT: [u8; 9] = [0xFF, 0xE0, 0x00, 0x07, b'A', b'V', b'I', b'1', 0x00];

fn grey_from_jpeg(data: &[u8], width: u32, height: u32) -> Result<Vec<u8>, ConvertError> {
    let with_tables;
    let data = if data.len() > 2 && !has_huffman_tables(data) {
        with_tables = [&data[..2], &AVI1_SEGMENT[..], &data[2..]].concat();
        with_tables.as_slice()
    } else {
        data
    };
    use zune_jpeg::zune_core::bytestream::ZCursor;
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;
    // Luma straight out of the decoder: no colour conversion of the chroma planes.
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::Luma);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(data), options);
    let grey = decoder
        .decode()
        .map_err(|error| ConvertError::Jpeg(error.to_string()))?;
    let (got_width, got_height) = decoder.dimensions().unwrap_or((0, 0));
    if (got_width, got_height) != (width as usize, height as usize) {
        return Err(ConvertError::WrongSize {
            got_width: got_width as u32,
            got_height: got_height as u32,
            width,
            height,
        });
    }
    Ok(grey)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grey_is_copied_without_the_stride_padding() {
        // 3x2 pixels, 4 bytes a row; the padding bytes are 99 and must not appear.
        let data = [1, 2, 3, 99, 4, 5, 6];
        assert_eq!(
            to_grey(PixelFormat::Grey, &data, 3, 2, 4).unwrap(),
            [1, 2, 3, 4, 5, 6]
        );
        assert_eq!(
            to_grey(PixelFormat::Grey, &[7, 8, 9, 10], 2, 2, 0).unwrap(),
            [7, 8, 9, 10]
        );
    }

    #[test]
    fn yuyv_keeps_the_y_bytes() {
        // Two rows of 2 pixels: Y0 U Y1 V.
        let data = [10, 128, 20, 129, 30, 127, 40, 126];
        assert_eq!(
            to_grey(PixelFormat::Yuyv, &data, 2, 2, 0).unwrap(),
            [10, 20, 30, 40]
        );
    }

    #[test]
    fn short_buffers_are_reported() {
        let error = to_grey(PixelFormat::Yuyv, &[0; 7], 2, 2, 0).unwrap_err();
        assert_eq!(
            error,
            ConvertError::TooShort {
                format: PixelFormat::Yuyv,
                got: 7,
                expected: 8,
                width: 2,
                height: 2,
                stride: 4
            }
        );
        // A stride smaller than a row is a broken driver answer, not a crash.
        assert!(to_grey(PixelFormat::Grey, &[0; 100], 8, 2, 4).is_err());
    }

    fn encode_jpeg(image: &image::GrayImage) -> Vec<u8> {
        let mut bytes = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 95)
            .encode_image(image)
            .unwrap();
        bytes
    }

    #[test]
    fn mjpeg_decodes_to_grey_close_to_the_original() {
        let original = image::GrayImage::from_fn(64, 48, |u, v| image::Luma([(u * 3 + v) as u8]));
        let jpeg = encode_jpeg(&original);
        let grey = to_grey(PixelFormat::Mjpeg, &jpeg, 64, 48, 0).unwrap();
        assert_eq!(grey.len(), 64 * 48);
        let worst = grey
            .iter()
            .zip(original.as_raw())
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        assert!(worst <= 6, "JPEG round trip differs by {worst} grey levels");
    }

    #[test]
    fn colour_mjpeg_becomes_its_luma() {
        let rgb = image::RgbImage::from_pixel(16, 16, image::Rgb([200, 100, 50]));
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95)
            .encode_image(&rgb)
            .unwrap();
        let grey = to_grey(PixelFormat::Mjpeg, &jpeg, 16, 16, 0).unwrap();
        // The JPEG's own Y: Rec. 601 luma of (200, 100, 50) is 124.
        assert!(
            grey.iter().all(|&g| g.abs_diff(124) <= 3),
            "{:?}",
            &grey[..4]
        );
    }

    /// Removes every DHT segment of a JPEG, as some UVC bridges send their frames.
    fn strip_huffman_tables(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        let mut offset = 2;
        loop {
            let marker = jpeg[offset + 1];
            if marker == 0xDA {
                out.extend_from_slice(&jpeg[offset..]);
                return out;
            }
            let length = usize::from(u16::from_be_bytes([jpeg[offset + 2], jpeg[offset + 3]]));
            if marker != 0xC4 {
                out.extend_from_slice(&jpeg[offset..offset + 2 + length]);
            }
            offset += 2 + length;
        }
    }

    #[test]
    fn mjpeg_without_huffman_tables_decodes_with_the_standard_ones() {
        let original =
            image::GrayImage::from_fn(32, 24, |u, v| image::Luma([(u * 5 + v * 3) as u8]));
        let jpeg = encode_jpeg(&original);
        assert!(has_huffman_tables(&jpeg));
        let stripped = strip_huffman_tables(&jpeg);
        assert!(stripped.len() < jpeg.len() && !has_huffman_tables(&stripped));
        // The encoder uses the Annex K tables, so the frame decodes to the same pixels.
        assert_eq!(
            to_grey(PixelFormat::Mjpeg, &stripped, 32, 24, 0).unwrap(),
            to_grey(PixelFormat::Mjpeg, &jpeg, 32, 24, 0).unwrap()
        );
    }

    #[test]
    fn broken_or_wrong_size_mjpeg_is_an_error() {
        assert!(matches!(
            to_grey(PixelFormat::Mjpeg, b"not a jpeg", 4, 4, 0),
            Err(ConvertError::Jpeg(_))
        ));
        let jpeg = encode_jpeg(&image::GrayImage::new(8, 8));
        assert_eq!(
            to_grey(PixelFormat::Mjpeg, &jpeg, 640, 480, 0).unwrap_err(),
            ConvertError::WrongSize {
                got_width: 8,
                got_height: 8,
                width: 640,
                height: 480
            }
        );
    }
}
