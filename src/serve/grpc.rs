//! The gRPC transport: `imle_vla.v1.PolicyService` (bidi `Infer`, unary `InferOnce`,
//! `GetMetadata`), grpc.health.v1 and server reflection. It decodes, hands off to the shared
//! pipeline, and encodes; nothing here touches the model.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use futures::{Stream, StreamExt};
use tonic::metadata::MetadataMap;
use tonic::{Request, Response, Status, Streaming};

use super::metrics::Transport;
use super::model::PolicyModel;
use super::pb;
use super::pb::policy_service_server::{PolicyService, PolicyServiceServer};
use super::pipeline::{self, AppState};

/// Requests of one stream that may be in flight at once. Responses still come back in request
/// order; a robot that pipelines a few requests gets them batched together.
const PER_STREAM_IN_FLIGHT: usize = 4;

pub struct GrpcPolicy<M: PolicyModel> {
    state: Arc<AppState<M>>,
}

impl<M: PolicyModel> GrpcPolicy<M> {
    pub fn new(state: Arc<AppState<M>>) -> Self {
        Self { state }
    }

    /// The service with deliberate message limits (tonic's default decode limit is 4 MiB).
    pub fn into_server(self) -> PolicyServiceServer<Self> {
        let limit = self.state.max_message_bytes();
        PolicyServiceServer::new(self)
            .max_decoding_message_size(limit)
            .max_encoding_message_size(limit)
    }
}

fn transport_deadline(md: &MetadataMap, received: Instant) -> Option<Instant> {
    let v = md.get("grpc-timeout")?.to_str().ok()?;
    pipeline::parse_grpc_timeout(v).map(|d| received + d)
}

/// Keeps the open-streams gauge right however the stream ends.
struct StreamGuard<M: PolicyModel>(Arc<AppState<M>>);

impl<M: PolicyModel> Drop for StreamGuard<M> {
    fn drop(&mut self) {
        self.0.session_closed(Transport::Grpc);
    }
}

type ResponseStream =
    Pin<Box<dyn Stream<Item = Result<pb::InferResponse, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl<M: PolicyModel> PolicyService for GrpcPolicy<M> {
    type InferStream = ResponseStream;

    async fn infer(
        &self,
        request: Request<Streaming<pb::InferRequest>>,
    ) -> Result<Response<ResponseStream>, Status> {
        let inbound = request.into_inner();
        let state = self.state.clone();
        state.session_opened(Transport::Grpc);
        let guard = StreamGuard(state.clone());

        // On shutdown the stream stops reading new requests; those already read are answered.
        let mut stop = state.stop_streams.clone();
        let stopped = async move {
            let _ = stop.wait_for(|s| *s).await;
        };
        let model_id = state.model.metadata().model_id.clone();
        let answers = inbound
            .take_until(stopped)
            .map(move |item| {
                let state = state.clone();
                let model_id = model_id.clone();
                async move {
                    match item {
                        Ok(req) => {
                            let received = Instant::now();
                            let answer =
                                pipeline::infer(&state, req, Transport::Grpc, received, None).await;
                            Ok(answer.to_pb(&model_id))
                        }
                        // A frame that does not decode (or is over the size limit) ends the stream
                        // with its status; the process serves on.
                        Err(status) => Err(status),
                    }
                }
            })
            .buffered(PER_STREAM_IN_FLIGHT)
            .scan(false, move |ended, item| {
                let _keep = &guard;
                if *ended {
                    return futures::future::ready(None);
                }
                *ended = item.is_err();
                futures::future::ready(Some(item))
            });
        Ok(Response::new(Box::pin(answers)))
    }

    async fn infer_once(
        &self,
        request: Request<pb::InferRequest>,
    ) -> Result<Response<pb::InferResponse>, Status> {
        let received = Instant::now();
        let deadline = transport_deadline(request.metadata(), received);
        let _session = self.state.batcher.unary_session();
        let answer = pipeline::infer(
            &self.state,
            request.into_inner(),
            Transport::Grpc,
            received,
            deadline,
        )
        .await;
        match answer.result {
            Ok(_) => Ok(Response::new(
                answer.to_pb(&self.state.model.metadata().model_id),
            )),
            Err(e) => Err(e.into()),
        }
    }

    async fn get_metadata(
        &self,
        _request: Request<pb::GetMetadataRequest>,
    ) -> Result<Response<pb::Metadata>, Status> {
        Ok(Response::new(self.state.metadata_pb()))
    }
}
