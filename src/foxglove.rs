//! Camera frames as Foxglove's well-known `foxglove.CompressedImage`: the protobuf message
//! (prost code that `build.rs` generates from `proto/foxglove/CompressedImage.proto`), its
//! schema as a serialised `FileDescriptorSet` with its imports (what Foxglove's SDKs write into
//! an MCAP schema record of encoding `protobuf`), and the PNG bytes it carries ([`to_png`],
//! [`from_png`], which `formats::lerobot` also calls for LeRobot's `image` feature).
//!
//! The only module that uses `png`, and the only user of `prost` outside `robot::wire`;
//! `episode_file` puts these bytes into MCAP and knows neither.

use crate::episode::Image;

mod proto {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
}

/// The schema name of an image channel (the message's full protobuf name).
pub const SCHEMA_NAME: &str = "foxglove.CompressedImage";
/// The schema and message encoding of an image channel.
pub const ENCODING: &str = "protobuf";
/// `foxglove/CompressedImage.proto` and `google/protobuf/timestamp.proto`, dependencies first,
/// as one serialised `google.protobuf.FileDescriptorSet`.
pub const DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/foxglove_descriptor_set.bin"));
/// The `format` pacl writes; the only one it reads.
const FORMAT: &str = "png";

/// Why bytes are not an image pacl can read.
#[derive(Debug, thiserror::Error)]
pub enum ImageMessageError {
    #[error("not a foxglove.CompressedImage message: {0}")]
    Message(#[from] prost::DecodeError),
    #[error("image format `{0}`, pacl reads `{FORMAT}`")]
    Format(String),
    #[error("bad PNG data: {0}")]
    Png(#[from] png::DecodingError),
    #[error("a PNG of {0:?} at {1:?}, pacl reads 8-bit RGB")]
    Layout(png::ColorType, png::BitDepth),
}

/// The message of one frame: `image` as PNG (lossless, so a frame reads back exactly as it was
/// rendered), stamped `time_ns` after the episode's start, in the camera's frame `frame_id`.
///
/// Panics if `image.rgb` does not hold `width × height × 3` bytes (an `Image` is built that
/// way; anything else is a programming error).
pub fn encode(image: &Image, frame_id: &str, time_ns: u64) -> Vec<u8> {
    use prost::Message;
    assert_eq!(image.rgb.len(), image.width as usize * image.height as usize * 3, "image bytes of {frame_id}");
    let data = to_png(image);
    let timestamp =
        prost_types::Timestamp { seconds: (time_ns / 1_000_000_000) as i64, nanos: (time_ns % 1_000_000_000) as i32 };
    proto::CompressedImage { timestamp: Some(timestamp), frame_id: frame_id.to_string(), data, format: FORMAT.into() }
        .encode_to_vec()
}

/// The frame of one message written by [`encode`] (any 8-bit RGB PNG in a
/// `foxglove.CompressedImage`).
pub fn decode(bytes: &[u8]) -> Result<Image, ImageMessageError> {
    use prost::Message;
    let message = proto::CompressedImage::decode(bytes)?;
    if message.format != FORMAT {
        return Err(ImageMessageError::Format(message.format));
    }
    from_png(&message.data)
}

/// `image` as an 8-bit RGB PNG (lossless): the data of [`encode`]'s message, and of LeRobot's
/// `image` feature (`formats::lerobot`).
///
/// Panics if `image.rgb` does not hold `width × height × 3` bytes.
pub fn to_png(image: &Image) -> Vec<u8> {
    assert_eq!(image.rgb.len(), image.width as usize * image.height as usize * 3, "image bytes");
    let mut data = Vec::new();
    let mut encoder = png::Encoder::new(&mut data, image.width, image.height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    // Rendered scenes are large flat areas: fdeflate's fast mode already shrinks them
    // several times, at a fraction of `Balanced`'s time.
    encoder.set_compression(png::Compression::Fast);
    let mut writer = encoder.write_header().expect("PNG header of a non-empty RGB image");
    writer.write_image_data(&image.rgb).expect("PNG data of the size checked above");
    writer.finish().expect("PNG into memory");
    data
}

/// The frame of an 8-bit RGB PNG (what [`to_png`] writes); other PNGs and bytes that are not one
/// are refused ([`ImageMessageError::Png`], [`ImageMessageError::Layout`]).
pub fn from_png(data: &[u8]) -> Result<Image, ImageMessageError> {
    let mut reader = png::Decoder::new(std::io::Cursor::new(data)).read_info()?;
    let info = reader.info();
    let (width, height, color, depth) = (info.width, info.height, info.color_type, info.bit_depth);
    if color != png::ColorType::Rgb || depth != png::BitDepth::Eight {
        return Err(ImageMessageError::Layout(color, depth));
    }
    let mut rgb = vec![0; width as usize * height as usize * 3];
    reader.next_frame(&mut rgb)?;
    Ok(Image { width, height, rgb })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(width: u32, height: u32) -> Image {
        let rgb = (0..width * height * 3).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
        Image { width, height, rgb }
    }

    #[test]
    fn frames_round_trip_exactly() {
        for (w, h) in [(1, 1), (84, 84), (5, 3)] {
            let image = frame(w, h);
            assert_eq!(decode(&encode(&image, "agentview", 1_500_000_000)).unwrap(), image);
        }
    }

    #[test]
    fn the_message_is_foxglove_s_compressed_image() {
        use prost::Message;
        let bytes = encode(&frame(2, 2), "robot0_eye_in_hand", 2_050_000_000);
        let message = proto::CompressedImage::decode(&bytes[..]).unwrap();
        assert_eq!((message.frame_id.as_str(), message.format.as_str()), ("robot0_eye_in_hand", "png"));
        assert_eq!(message.timestamp, Some(prost_types::Timestamp { seconds: 2, nanos: 50_000_000 }));
        assert_eq!(&message.data[1..4], b"PNG");
        let set = prost_types::FileDescriptorSet::decode(DESCRIPTOR_SET).unwrap();
        let names: Vec<_> = set.file.iter().map(|f| f.name()).collect();
        assert_eq!(names, ["google/protobuf/timestamp.proto", "foxglove/CompressedImage.proto"]);
        let image = &set.file[1];
        assert_eq!((image.package(), image.message_type[0].name()), ("foxglove", "CompressedImage"));
    }

    #[test]
    fn other_formats_and_bad_bytes_are_refused() {
        use prost::Message;
        let jpeg = proto::CompressedImage { format: "jpeg".into(), ..Default::default() }.encode_to_vec();
        assert!(matches!(decode(&jpeg), Err(ImageMessageError::Format(f)) if f == "jpeg"));
        let not_png = proto::CompressedImage { format: "png".into(), data: vec![1, 2, 3], ..Default::default() };
        assert!(matches!(decode(&not_png.encode_to_vec()), Err(ImageMessageError::Png(_))));
        assert!(matches!(decode(&[0xff, 0xff, 0xff]), Err(ImageMessageError::Message(_))));
    }
}
