//! The gRPC codec: prost's, with a bound on how many samples one message decodes into.
//!
//! Protobuf lets a client say a lot in few bytes: an empty `OnboardSample` is two bytes
//! on the wire and eighty in memory, so a message at the transport's limit (twice
//! `max_message_bytes`) could decode into hundreds of megabytes before any check of
//! the server's ran. A client message is counted on the wire first (no allocation);
//! one that holds more samples than [`MAX_DECODED_SAMPLES`] is not decoded and ends
//! its stream `OUT_OF_RANGE`, as a frame beyond the transport's limit does. A batch
//! under that bound but over `max_batch_samples` is decoded and refused in band.

use std::any::TypeId;
use std::marker::PhantomData;

use bytes::Buf;
use prost::Message;
use tonic::Status;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic_prost::{ProstDecoder, ProstEncoder};

use super::proto as pb;

/// The most samples one client message may hold (`max_batch_samples` may not be set
/// above it): ten times the default batch limit, about 8 MB decoded.
pub const MAX_DECODED_SAMPLES: usize = 100_000;

/// [`tonic_prost::ProstCodec`] with [`BoundedDecoder`].
#[derive(Debug)]
pub struct BoundedCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for BoundedCodec<T, U> {
    fn default() -> Self {
        BoundedCodec(PhantomData)
    }
}

impl<T, U> Codec for BoundedCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = BoundedDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstEncoder::default()
    }

    fn decoder(&mut self) -> Self::Decoder {
        BoundedDecoder(ProstDecoder::default())
    }
}

/// Prost's decoder, which first counts a client message's samples on the wire.
#[derive(Debug)]
pub struct BoundedDecoder<U>(ProstDecoder<U>);

impl<U: Message + Default + 'static> Decoder for BoundedDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        if TypeId::of::<U>() == TypeId::of::<pb::ClientMessage>() {
            // the whole message is in one piece (tonic's buffer), and not consumed here
            let n = samples_in_client_message(buf.chunk());
            if n > MAX_DECODED_SAMPLES {
                return Err(Status::out_of_range(format!(
                    "samples: {n} in one message, more than the {MAX_DECODED_SAMPLES} any \
                     message may hold (and max_batch_samples per batch): split the batch"
                )));
            }
        }
        self.0.decode(buf)
    }

    fn buffer_settings(&self) -> BufferSettings {
        self.0.buffer_settings()
    }
}

/// Samples (entries of `SampleBatch`'s four repeated fields) in an encoded
/// `ClientMessage`, over every `samples` field it carries (prost merges repeats). A
/// message that does not parse counts what came before the fault: prost refuses it.
pub fn samples_in_client_message(bytes: &[u8]) -> usize {
    const SAMPLES: u64 = 2; // ClientMessage.samples
    let mut n = 0;
    for_each_field(bytes, |field, value| {
        if let (SAMPLES, Value::Bytes(batch)) = (field, value) {
            for_each_field(batch, |field, value| {
                // imu, onboard, gnss, external_velocity
                if (1..=4).contains(&field) && matches!(value, Value::Bytes(_)) {
                    n += 1;
                }
            });
        }
    });
    n
}

/// A field's value on the wire.
enum Value<'a> {
    Bytes(&'a [u8]),
    Other,
}

/// Calls `f` with each field number and value of an encoded message, until its end or
/// the first thing that does not parse.
fn for_each_field<'a>(mut bytes: &'a [u8], mut f: impl FnMut(u64, Value<'a>)) {
    while bytes.has_remaining() {
        let Ok(key) = prost::encoding::decode_varint(&mut bytes) else {
            return;
        };
        let (field, wire) = (key >> 3, key & 7);
        let value = match wire {
            0 => match prost::encoding::decode_varint(&mut bytes) {
                Ok(_) => Value::Other,
                Err(_) => return,
            },
            1 | 5 => {
                let width = if wire == 1 { 8 } else { 4 };
                if bytes.len() < width {
                    return;
                }
                bytes.advance(width);
                Value::Other
            }
            2 => {
                let Ok(len) = prost::encoding::decode_varint(&mut bytes) else {
                    return;
                };
                let Some(len) = usize::try_from(len).ok().filter(|l| *l <= bytes.len()) else {
                    return;
                };
                let (value, rest) = bytes.split_at(len);
                bytes = rest;
                Value::Bytes(value)
            }
            // groups (deprecated) and unknown wire types: prost decides
            _ => return,
        };
        f(field, value);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(imu: usize, onboard: usize) -> pb::ClientMessage {
        pb::ClientMessage {
            message: Some(pb::client_message::Message::Samples(pb::SampleBatch {
                imu: vec![
                    pb::ImuSample {
                        t: 1.5,
                        accel: Some(pb::Vector3 {
                            x: 0.1,
                            y: -0.2,
                            z: 9.81
                        }),
                        gyro: None,
                    };
                    imu
                ],
                onboard: vec![Default::default(); onboard],
                gnss: vec![Default::default(); 2],
                external_velocity: vec![Default::default(); 1],
            })),
        }
    }

    #[test]
    fn a_client_messages_samples_are_counted_on_the_wire() {
        assert_eq!(samples_in_client_message(&batch(10, 5).encode_to_vec()), 18);
        // empty samples are two bytes each: counted all the same
        assert_eq!(
            samples_in_client_message(&batch(0, 200_000).encode_to_vec()),
            200_003
        );
        // two samples fields in one message are merged by prost: both counted
        let mut twice = batch(3, 0).encode_to_vec();
        twice.extend(batch(4, 0).encode_to_vec());
        let merged = pb::ClientMessage::decode(twice.as_slice()).expect("decodes");
        let Some(pb::client_message::Message::Samples(b)) = merged.message else {
            panic!("a batch");
        };
        let merged = b.imu.len() + b.onboard.len() + b.gnss.len() + b.external_velocity.len();
        assert_eq!(samples_in_client_message(&twice), merged);
        // an open holds no samples; nothing that fails to parse counts past its fault
        let open = pb::ClientMessage {
            message: Some(pb::client_message::Message::Open(pb::OpenSession {
                vehicle_id: "car".into(),
                snapshot: vec![0x12; 1000],
                ..Default::default()
            })),
        };
        assert_eq!(samples_in_client_message(&open.encode_to_vec()), 0);
        let bytes = batch(10, 0).encode_to_vec();
        assert!(samples_in_client_message(&bytes[..bytes.len() / 2]) <= 10);
        assert_eq!(samples_in_client_message(&[0xff; 16]), 0);
    }
}
