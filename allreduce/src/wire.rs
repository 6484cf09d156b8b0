//! `Peer.Ring` on the wire without copying payloads: gRPC's length-prefixed framing of
//! `RingChunk` written and read by hand over HTTP/2 bodies.
//!
//! tonic's codec copies every message it sends into its encode buffer and every frame it
//! receives into its decode buffer. Here a chunk's values go out as they lie in memory (the
//! prefix and the scalar fields in a frame of their own) and come in as slices of the HTTP/2
//! frames that carried them. The bytes are those of any gRPC implementation of the service in
//! `monodist.proto`: the tests below talk to tonic's generated client and server.

use std::collections::VecDeque;

use bytes::{Buf, BufMut, Bytes, BytesMut};
use http_body::Frame;
use http_body_util::{BodyExt, StreamBody};
use prost::Message;
use prost::encoding::{WireType, encode_key, encode_varint, encoded_len_varint, key_len};
use proto::RingChunk;
use tokio::sync::mpsc::UnboundedReceiver;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::UnboundedReceiverStream;
use tonic::body::Body;
use tonic::codegen::Service;
use tonic::metadata::MetadataMap;
use tonic::transport::Channel;
use tonic::{Code, Status};

/// The path of `Peer.Ring`.
pub const RING_PATH: &str = "/monodist.v1.Peer/Ring";

/// gRPC's message prefix: a compression flag and the big-endian length.
const PREFIX_BYTES: usize = 5;

/// `RingChunk.data`'s field number; `tests` compare with prost's encoding of the message.
const DATA_FIELD: u32 = 5;

/// The two frames of one message: the prefix with every field but the data, then the data.
pub(crate) fn encode(mut chunk: RingChunk) -> [Bytes; 2] {
    let data = std::mem::take(&mut chunk.data);
    let fields = chunk.encoded_len();
    let data_key = key_len(DATA_FIELD) + encoded_len_varint(data.len() as u64);
    let message = fields + data_key + data.len();
    let mut head = BytesMut::with_capacity(PREFIX_BYTES + fields + data_key);
    head.put_u8(0);
    head.put_u32(u32::try_from(message).expect("chunks are far below 4 GiB"));
    chunk.encode(&mut head).expect("capacity reserved");
    encode_key(DATA_FIELD, WireType::LengthDelimited, &mut head);
    encode_varint(data.len() as u64, &mut head);
    [head.freeze(), data]
}

/// Calls `Peer.Ring` on `channel` with `metadata`, streaming the frames `outgoing` yields
/// (see [`encode`]) until it closes; returns the callee's answer.
pub(crate) async fn call(
    mut channel: Channel,
    metadata: MetadataMap,
    outgoing: UnboundedReceiver<Bytes>,
) -> Result<(), Status> {
    let frames =
        UnboundedReceiverStream::new(outgoing).map(|data| Ok::<_, Status>(Frame::data(data)));
    let mut request = http::Request::builder()
        .method(http::Method::POST)
        .uri(RING_PATH)
        .header(http::header::CONTENT_TYPE, "application/grpc")
        .header(http::header::TE, "trailers")
        .body(Body::new(StreamBody::new(frames)))
        .expect("a valid request");
    request.headers_mut().extend(metadata.into_headers());
    let transport = |e: tonic::transport::Error| Status::from_error(Box::new(e));
    std::future::poll_fn(|cx| channel.poll_ready(cx))
        .await
        .map_err(transport)?;
    let response = channel.call(request).await.map_err(transport)?;
    // A refusal comes as headers only; an answer after a stream has its status in trailers.
    let status = match Status::from_header_map(response.headers()) {
        Some(status) => status,
        None if !response.status().is_success() => {
            return Err(Status::unknown(format!(
                "the next rank answered HTTP {}",
                response.status()
            )));
        }
        None => {
            let answer = response.into_body().collect().await?;
            answer
                .trailers()
                .and_then(Status::from_header_map)
                .unwrap_or_else(|| Status::unknown("the next rank answered without a gRPC status"))
        }
    };
    match status.code() {
        Code::Ok => Ok(()),
        _ => Err(status),
    }
}

/// The messages of a request body, decoded as they complete.
pub(crate) struct ChunkReader {
    body: Body,
    /// Received and not yet decoded, in order.
    frames: VecDeque<Bytes>,
    buffered: usize,
}

impl ChunkReader {
    pub fn new(body: Body) -> ChunkReader {
        ChunkReader {
            body,
            frames: VecDeque::new(),
            buffered: 0,
        }
    }

    /// The next message, or `None` where the stream ended between two messages.
    pub async fn message(&mut self) -> Result<Option<RingChunk>, Status> {
        if !self.fill(PREFIX_BYTES).await? {
            return match self.buffered {
                0 => Ok(None),
                n => Err(truncated(n, PREFIX_BYTES)),
            };
        }
        let mut prefix = self.take(PREFIX_BYTES);
        let compressed = prefix.get_u8();
        let len = prefix.get_u32() as usize;
        if compressed != 0 {
            return Err(Status::unimplemented(
                "a compressed ring chunk: the ring sends uncompressed messages",
            ));
        }
        if len > proto::MAX_MESSAGE_BYTES {
            return Err(Status::resource_exhausted(format!(
                "a ring chunk of {len} bytes, above the limit of {} bytes",
                proto::MAX_MESSAGE_BYTES
            )));
        }
        if !self.fill(len).await? {
            return Err(truncated(self.buffered, len));
        }
        RingChunk::decode(self.take(len))
            .map(Some)
            .map_err(|e| Status::invalid_argument(format!("a malformed ring chunk: {e}")))
    }

    /// Receives until `bytes` are buffered; false if the body ends first.
    async fn fill(&mut self, bytes: usize) -> Result<bool, Status> {
        while self.buffered < bytes {
            let Some(frame) = self.body.frame().await else {
                return Ok(false);
            };
            // Trailers carry nothing a client stream needs.
            if let Ok(data) = frame?.into_data()
                && !data.is_empty()
            {
                self.buffered += data.len();
                self.frames.push_back(data);
            }
        }
        Ok(true)
    }

    /// The next `len` buffered bytes, as slices of the frames.
    fn take(&mut self, len: usize) -> Slices {
        let mut parts = VecDeque::new();
        let mut left = len;
        while left > 0 {
            let front = self.frames.front_mut().expect("`fill` buffered enough");
            if front.len() > left {
                parts.push_back(front.split_to(left));
                left = 0;
            } else {
                left -= front.len();
                parts.push_back(self.frames.pop_front().expect("non-empty"));
            }
        }
        self.buffered -= len;
        Slices {
            parts,
            remaining: len,
        }
    }
}

fn truncated(found: usize, expected: usize) -> Status {
    Status::data_loss(format!(
        "the stream ended inside a message: {found} of {expected} bytes"
    ))
}

/// One message as the (non-empty) slices of the frames that carried it.
struct Slices {
    parts: VecDeque<Bytes>,
    remaining: usize,
}

impl Buf for Slices {
    fn remaining(&self) -> usize {
        self.remaining
    }

    fn chunk(&self) -> &[u8] {
        self.parts.front().map_or(&[], |b| b)
    }

    fn advance(&mut self, mut cnt: usize) {
        assert!(cnt <= self.remaining, "advance past the end of a message");
        self.remaining -= cnt;
        while cnt > 0 {
            let front = self.parts.front_mut().expect("counted");
            if cnt < front.len() {
                front.advance(cnt);
                return;
            }
            cnt -= front.len();
            self.parts.pop_front();
        }
    }

    /// What prost decodes the data field with: a slice of the frame when the data lies in one
    /// (as the ring sends it), a copy only when it straddles frames.
    fn copy_to_bytes(&mut self, len: usize) -> Bytes {
        if let Some(front) = self.parts.front_mut()
            && front.len() >= len
        {
            let bytes = front.split_to(len);
            if front.is_empty() {
                self.parts.pop_front();
            }
            self.remaining -= len;
            return bytes;
        }
        let mut copy = BytesMut::with_capacity(len);
        copy.put((&mut *self).take(len));
        copy.freeze()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(data: &[u8]) -> RingChunk {
        RingChunk {
            round: 300,
            step: 0,
            segment: 7,
            piece: 1 << 20,
            data: Bytes::copy_from_slice(data),
        }
    }

    #[test]
    fn the_frames_are_prosts_encoding_with_the_grpc_prefix() {
        let message = chunk(&[1, 2, 3, 250, 0, 9]);
        let [head, data] = encode(message.clone());
        assert_eq!(data, message.data, "the data goes out as it was given");
        let body = message.encode_to_vec();
        let mut expected = vec![0u8];
        expected.extend((body.len() as u32).to_be_bytes());
        expected.extend(body);
        assert_eq!([&head[..], &data[..]].concat(), expected);
    }

    #[tokio::test]
    async fn messages_split_anywhere_decode_and_the_data_is_not_copied() {
        let messages = [chunk(&[5; 100]), chunk(&[]), chunk(&[7; 3])];
        let wire: Vec<u8> = messages
            .iter()
            .flat_map(|m| encode(m.clone()).concat())
            .collect();
        for cut in [1, 4, 5, 6, 17, 30, wire.len()] {
            let frames: Vec<Result<_, Status>> = wire
                .chunks(cut)
                .map(|c| Ok(http_body::Frame::data(Bytes::copy_from_slice(c))))
                .collect();
            let body = http_body_util::StreamBody::new(tokio_stream::iter(frames));
            let mut reader = ChunkReader::new(Body::new(body));
            for expected in &messages {
                let got = reader.message().await.unwrap().unwrap();
                assert_eq!(&got, expected, "frames of {cut} bytes");
            }
            assert_eq!(reader.message().await.unwrap(), None);
        }
        // Frames as the ring sends them: the data is a slice of its frame.
        let [head, data] = encode(chunk(&[9; 64]));
        let address = data.as_ptr();
        let frames: Vec<Result<_, Status>> = vec![
            Ok(http_body::Frame::data(head)),
            Ok(http_body::Frame::data(data)),
        ];
        let body = http_body_util::StreamBody::new(tokio_stream::iter(frames));
        let got = ChunkReader::new(Body::new(body))
            .message()
            .await
            .unwrap()
            .unwrap();
        assert_eq!(got.data.as_ptr(), address);
    }

    #[tokio::test]
    async fn a_stream_ending_inside_a_message_is_an_error() {
        let wire = encode(chunk(&[1; 40])).concat();
        let message = wire.len() - 5;
        let cases = [
            (3, "3 of 5 bytes".to_string()),
            (20, format!("15 of {message} bytes")),
        ];
        for (end, says) in cases {
            let frames: Vec<Result<_, Status>> = vec![Ok(http_body::Frame::data(
                Bytes::copy_from_slice(&wire[..end]),
            ))];
            let body = http_body_util::StreamBody::new(tokio_stream::iter(frames));
            let error = ChunkReader::new(Body::new(body))
                .message()
                .await
                .unwrap_err();
            assert_eq!(error.code(), tonic::Code::DataLoss);
            assert!(error.message().ends_with(&says), "{error}");
        }
    }

    /// Interoperability with tonic's generated code for the same service.
    mod interop {
        use std::net::SocketAddr;
        use std::time::Duration;

        use proto::auth::Token;
        use proto::peer_client::PeerClient;
        use proto::peer_server::{Peer, PeerServer};
        use proto::{RingAck, RingChunk};
        use tokio::sync::mpsc;
        use tonic::transport::server::TcpIncoming;
        use tonic::{Code, Request, Response, Status, Streaming};

        use super::chunk;
        use crate::loopback::start_peer;
        use crate::peer::{RANK_HEADER, RUN_HEADER};
        use crate::wire::{call, encode};

        fn loopback() -> SocketAddr {
            SocketAddr::from(([127, 0, 0, 1], 0))
        }

        /// Larger than an HTTP/2 frame, so that tonic's client splits it.
        fn messages() -> Vec<RingChunk> {
            vec![chunk(&[3; 3 << 20]), chunk(&[]), chunk(&[1, 2, 3, 4])]
        }

        fn ring_request<T>(message: T, rank: &str) -> Request<T> {
            let mut request = Request::new(message);
            request
                .metadata_mut()
                .insert(RANK_HEADER, rank.parse().unwrap());
            request
                .metadata_mut()
                .insert(RUN_HEADER, "run".parse().unwrap());
            request
        }

        #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
        async fn tonics_client_streams_into_this_server() {
            let token = Token::generate();
            let (address, mut inbox) = start_peer(loopback(), &token).unwrap();
            let channel = proto::transport::endpoint(&address.to_string(), None)
                .unwrap()
                .connect()
                .await
                .unwrap();
            let client = PeerClient::with_interceptor(channel, token.attach())
                .max_encoding_message_size(proto::MAX_MESSAGE_BYTES);
            let ring = |rank: &str, messages: Vec<RingChunk>| {
                let mut client = client.clone();
                let request = ring_request(tokio_stream::iter(messages), rank);
                tokio::spawn(async move { client.ring(request).await })
            };
            let accepting = tokio::spawn(async move {
                let link = inbox.accept(0, "a:1", "run", Duration::from_secs(10)).await;
                (inbox, link)
            });
            // A call that names no rank is refused at once, before the inbox hears of it ...
            let nameless = client.clone().ring(tokio_stream::iter(Vec::new())).await;
            let nameless = nameless.unwrap_err();
            assert_eq!(nameless.code(), Code::InvalidArgument, "{nameless}");
            // ... the inbox refuses a caller that is not its predecessor ...
            let refusal = ring("1", Vec::new()).await.unwrap().unwrap_err();
            assert_eq!(refusal.code(), Code::PermissionDenied);
            assert!(
                refusal
                    .message()
                    .contains("rank 0 of run run, not of rank 1"),
                "{refusal}"
            );
            // ... and takes the stream of the one that is.
            let accepted = ring("0", messages());
            let (mut inbox, link) = accepting.await.unwrap();
            let mut link = link.unwrap();
            // Once connected, any other caller is answered too, not left waiting.
            inbox.refuse();
            let late = ring("0", Vec::new()).await.unwrap().unwrap_err();
            assert_eq!(late.code(), Code::FailedPrecondition);
            assert!(late.message().contains("ring is connected"), "{late}");
            for expected in messages() {
                assert_eq!(link.stream.message().await.unwrap().unwrap(), expected);
            }
            assert_eq!(link.stream.message().await.unwrap(), None);
            drop(link);
            accepted.await.unwrap().unwrap();
        }

        /// Collects what it is sent and answers with `answer`.
        struct Collect {
            received: mpsc::UnboundedSender<RingChunk>,
            answer: Result<(), Status>,
        }

        #[tonic::async_trait]
        impl Peer for Collect {
            async fn ring(
                &self,
                request: Request<Streaming<RingChunk>>,
            ) -> Result<Response<RingAck>, Status> {
                assert_eq!(request.metadata().get(RANK_HEADER).unwrap(), "0");
                let mut stream = request.into_inner();
                while let Some(message) = stream.message().await? {
                    self.received.send(message).unwrap();
                }
                self.answer.clone().map(|()| Response::new(RingAck {}))
            }
        }

        #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
        async fn this_client_streams_into_tonics_server() {
            for answer in [Ok(()), Err(Status::permission_denied("not you"))] {
                let (received, mut collected) = mpsc::unbounded_channel();
                let incoming = TcpIncoming::bind(loopback()).unwrap();
                let address = incoming.local_addr().unwrap();
                let service = Collect {
                    received,
                    answer: answer.clone(),
                };
                let server =
                    PeerServer::new(service).max_decoding_message_size(proto::MAX_MESSAGE_BYTES);
                tokio::spawn(
                    proto::transport::server(None)
                        .unwrap()
                        .add_service(server)
                        .serve_with_incoming(incoming),
                );
                let channel = proto::transport::endpoint(&address.to_string(), None)
                    .unwrap()
                    .connect()
                    .await
                    .unwrap();
                let (frames, outgoing) = mpsc::unbounded_channel();
                for message in messages() {
                    for frame in encode(message) {
                        frames.send(frame).unwrap();
                    }
                }
                drop(frames);
                let metadata = ring_request((), "0").into_parts().0;
                let result = call(channel, metadata, outgoing).await;
                for expected in messages() {
                    assert_eq!(collected.recv().await.unwrap(), expected);
                }
                match answer {
                    Ok(()) => result.unwrap(),
                    Err(refusal) => {
                        let got = result.unwrap_err();
                        assert_eq!((got.code(), got.message()), (refusal.code(), "not you"));
                    }
                }
            }
        }
    }
}
