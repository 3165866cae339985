//! The recording's on-disk layout: LeRobot v3 columns plus `imle_vla.*`, the meta files, and
//! the reader replay uses. `train::lerobot::Dataset::open` reads the same files for training.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use arrow_array::builder::{
    BinaryBuilder, Float32Builder, Float64Builder, Int64Builder, ListBuilder, StringBuilder,
    UInt64Builder,
};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type};
use arrow_array::{ArrayRef, RecordBatch, StructArray};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use prost::Message;
use serde_json::{json, Value};

use crate::serve::pb;

/// LeRobot needs a frame rate; a server does not know its robots' control rate, so timestamps are
/// `frame_index / NOMINAL_FPS` and the real receipt times are in `imle_vla.received_unix_ms`.
pub const NOMINAL_FPS: f64 = 10.0;

/// Column of the request as received: protobuf `InferRequest` bytes, seed included.
pub const REQUEST: &str = "imle_vla.request";
/// Column of the whole answered chunk, row-major `[horizon, action_dim]` floats.
pub const ACTIONS: &str = "imle_vla.actions";
/// Column of the name of the head that answered.
pub const HEAD: &str = "imle_vla.head";
/// Column of that head's version, as `imle_vla_model_info` names it.
pub const HEAD_VERSION: &str = "imle_vla.head_version";
/// Column of the robot session number (also in `meta/episodes`).
pub const SESSION: &str = "imle_vla.session";
/// Column of the server's total time for the request, milliseconds.
pub const TOTAL_MS: &str = "imle_vla.total_ms";
/// Column of the wall-clock receipt time, milliseconds since the Unix epoch.
pub const RECEIVED_UNIX_MS: &str = "imle_vla.received_unix_ms";

/// The dataset key of a model camera slot (`observation.images.base_0_rgb`): the trainer maps a
/// key whose last part is a slot name back to that slot.
pub fn camera_key(slot: &str) -> String {
    format!("observation.images.{slot}")
}

/// One recorded request, ready to be written (images already PNG-encoded).
#[derive(Clone, Debug)]
pub struct Row {
    /// The robot session's number in this recording (0, 1, ... in order of first request).
    pub session: i64,
    /// Position in the robot session (over every file and episode of it).
    pub session_frame: i64,
    /// Index of the prompt in `meta/tasks.parquet`.
    pub task_index: i64,
    /// PNG bytes, one per camera in the recording's camera order.
    pub images: Vec<Vec<u8>>,
    /// The robot state as the client sent it (unnormalised).
    pub state: Vec<f32>,
    /// The chunk's first action (what the robot executes next).
    pub action: Vec<f32>,
    /// The whole chunk, row-major `[horizon, action_dim]`.
    pub actions: Vec<f32>,
    /// Rows of `actions`.
    pub horizon: i64,
    /// The request as received (protobuf), seed included.
    pub request: Vec<u8>,
    /// The request's id as the client chose it (may be empty).
    pub request_id: String,
    /// The head that answered.
    pub head: String,
    /// Its version, as `imle_vla_model_info` names it.
    pub head_version: String,
    /// The served model's id.
    pub model_id: String,
    /// `grpc`, `http` or `websocket`.
    pub transport: String,
    /// The noise seed; `None` when the request carried its noise otherwise.
    pub seed: Option<u64>,
    /// Wall-clock receipt time, milliseconds since the Unix epoch.
    pub received_unix_ms: i64,
    /// Queue, backbone, head and total times, milliseconds.
    pub timings_ms: [f64; 4],
    /// Requests in the engine batch this one ran in.
    pub batch_size: i64,
}

impl Row {
    /// About what the row adds to a data file, for deciding when to write one.
    pub fn bytes(&self) -> u64 {
        let images: usize = self.images.iter().map(Vec::len).sum();
        (images + self.request.len() + 4 * (self.state.len() + self.actions.len()) + 256) as u64
    }
}

/// Where a row lands: assigned when its file is written.
#[derive(Clone, Copy, Debug)]
pub struct Placement {
    /// The episode (one session's run of frames with one task) the row belongs to.
    pub episode_index: i64,
    /// Position within that episode, from 0.
    pub frame_index: i64,
    /// Position in the whole recording, from 0 (LeRobot's global `index`).
    pub index: i64,
}

fn float_list(name: &str) -> Field {
    Field::new(
        name,
        DataType::List(Arc::new(Field::new("item", DataType::Float32, true))),
        false,
    )
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

const STRINGS: [&str; 5] = [
    "imle_vla.request_id",
    HEAD,
    HEAD_VERSION,
    "imle_vla.model_id",
    "imle_vla.transport",
];
const TIMINGS: [&str; 4] = [
    "imle_vla.queue_ms",
    "imle_vla.backbone_ms",
    "imle_vla.head_ms",
    TOTAL_MS,
];

/// The data file of `rows` (cameras under `camera_key(slot)` for each of `cams`).
pub fn record_batch(cams: &[String], rows: &[(Row, Placement)]) -> Result<RecordBatch> {
    let mut fields = Vec::new();
    for c in cams {
        fields.push(Field::new(
            camera_key(c),
            DataType::Struct(image_fields()),
            false,
        ));
    }
    fields.push(float_list("observation.state"));
    fields.push(float_list("action"));
    fields.push(Field::new("timestamp", DataType::Float32, false));
    for n in ["frame_index", "episode_index", "index", "task_index"] {
        fields.push(Field::new(n, DataType::Int64, false));
    }
    fields.push(float_list(ACTIONS));
    fields.push(Field::new(REQUEST, DataType::Binary, false));
    for n in STRINGS {
        fields.push(Field::new(n, DataType::Utf8, false));
    }
    fields.push(Field::new("imle_vla.seed", DataType::UInt64, true));
    for n in [
        SESSION,
        "imle_vla.session_frame",
        "imle_vla.horizon",
        "imle_vla.batch_size",
        RECEIVED_UNIX_MS,
    ] {
        fields.push(Field::new(n, DataType::Int64, false));
    }
    for n in TIMINGS {
        fields.push(Field::new(n, DataType::Float64, false));
    }

    let mut cols: Vec<ArrayRef> = Vec::new();
    for (ci, _) in cams.iter().enumerate() {
        let mut b = BinaryBuilder::new();
        let mut p = StringBuilder::new();
        for (r, _) in rows {
            b.append_value(&r.images[ci]);
            p.append_null();
        }
        cols.push(Arc::new(StructArray::new(
            image_fields(),
            vec![
                Arc::new(b.finish()) as ArrayRef,
                Arc::new(p.finish()) as ArrayRef,
            ],
            None,
        )));
    }
    let list = |get: &dyn Fn(&Row) -> &[f32]| -> ArrayRef {
        let mut b = ListBuilder::new(Float32Builder::new());
        for (r, _) in rows {
            b.values().append_slice(get(r));
            b.append(true);
        }
        Arc::new(b.finish())
    };
    cols.push(list(&|r| &r.state));
    cols.push(list(&|r| &r.action));
    let mut ts = Float32Builder::new();
    for (_, p) in rows {
        ts.append_value((p.frame_index as f64 / NOMINAL_FPS) as f32);
    }
    cols.push(Arc::new(ts.finish()));
    let ints = |get: &dyn Fn(&Row, &Placement) -> i64| -> ArrayRef {
        let mut b = Int64Builder::new();
        for (r, p) in rows {
            b.append_value(get(r, p));
        }
        Arc::new(b.finish())
    };
    cols.push(ints(&|_, p| p.frame_index));
    cols.push(ints(&|_, p| p.episode_index));
    cols.push(ints(&|_, p| p.index));
    cols.push(ints(&|r, _| r.task_index));
    cols.push(list(&|r| &r.actions));
    let mut req = BinaryBuilder::new();
    for (r, _) in rows {
        req.append_value(&r.request);
    }
    cols.push(Arc::new(req.finish()));
    let strings = |get: &dyn Fn(&Row) -> &str| -> ArrayRef {
        let mut b = StringBuilder::new();
        for (r, _) in rows {
            b.append_value(get(r));
        }
        Arc::new(b.finish())
    };
    cols.push(strings(&|r| &r.request_id));
    cols.push(strings(&|r| &r.head));
    cols.push(strings(&|r| &r.head_version));
    cols.push(strings(&|r| &r.model_id));
    cols.push(strings(&|r| &r.transport));
    let mut seed = UInt64Builder::new();
    for (r, _) in rows {
        seed.append_option(r.seed);
    }
    cols.push(Arc::new(seed.finish()));
    cols.push(ints(&|r, _| r.session));
    cols.push(ints(&|r, _| r.session_frame));
    cols.push(ints(&|r, _| r.horizon));
    cols.push(ints(&|r, _| r.batch_size));
    cols.push(ints(&|r, _| r.received_unix_ms));
    for i in 0..TIMINGS.len() {
        let mut b = Float64Builder::new();
        for (r, _) in rows {
            b.append_value(r.timings_ms[i]);
        }
        cols.push(Arc::new(b.finish()));
    }
    Ok(RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)?)
}

/// `info.json`'s `features`: LeRobot's own, then the `imle_vla.*` columns.
pub fn features(cams: &[String], hw: (u32, u32), state_dim: usize, action_dim: usize) -> Value {
    let mut f = serde_json::Map::new();
    for c in cams {
        f.insert(
            camera_key(c),
            json!({"dtype": "image", "shape": [hw.0, hw.1, 3], "names": ["height", "width", "channels"]}),
        );
    }
    let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
    f.insert(
        "observation.state".into(),
        json!({"dtype": "float32", "shape": [state_dim], "names": null}),
    );
    f.insert(
        "action".into(),
        json!({"dtype": "float32", "shape": [action_dim], "names": null}),
    );
    f.insert("timestamp".into(), scalar("float32"));
    for n in ["frame_index", "episode_index", "index", "task_index"] {
        f.insert(n.into(), scalar("int64"));
    }
    // The chunk's length varies with nothing but the model; one flat list per row.
    f.insert(
        ACTIONS.into(),
        json!({"dtype": "float32", "shape": [null], "names": null}),
    );
    f.insert(REQUEST.into(), scalar("binary"));
    for n in STRINGS {
        f.insert(n.into(), scalar("string"));
    }
    f.insert("imle_vla.seed".into(), scalar("uint64"));
    for n in [
        SESSION,
        "imle_vla.session_frame",
        "imle_vla.horizon",
        "imle_vla.batch_size",
        RECEIVED_UNIX_MS,
    ] {
        f.insert(n.into(), scalar("int64"));
    }
    for n in TIMINGS {
        f.insert(n.into(), scalar("float64"));
    }
    Value::Object(f)
}

/// Writes a parquet file through a temporary name (not `*.parquet`, so a reader listing the
/// folder never sees half a file), then renames it into place.
pub fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<u64> {
    let tmp = path.with_extension("parquet.tmp");
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let f = File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    let mut w = ArrowWriter::try_new(f, batch.schema(), None)?;
    w.write(batch)?;
    w.close()?;
    std::fs::rename(&tmp, path)?;
    Ok(std::fs::metadata(path)?.len())
}

/// Writes a small text file through a temporary name.
pub fn write_text(path: &Path, text: &str) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// `meta/tasks.parquet` from task index -> prompt.
pub fn tasks_batch(tasks: &BTreeMap<i64, String>) -> Result<RecordBatch> {
    let mut ti = Int64Builder::new();
    let mut t = StringBuilder::new();
    for (i, s) in tasks {
        ti.append_value(*i);
        t.append_value(s);
    }
    Ok(RecordBatch::try_new(
        Arc::new(Schema::new(vec![
            Field::new("task_index", DataType::Int64, false),
            Field::new("task", DataType::Utf8, false),
        ])),
        vec![Arc::new(ti.finish()), Arc::new(t.finish())],
    )?)
}

/// One row of `meta/episodes`: an episode's extent and file.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct EpisodeMeta {
    /// The episode's number in the recording.
    pub episode_index: i64,
    /// Frames in it.
    pub length: i64,
    /// Global `index` of its first frame (`dataset_from_index`).
    pub from: i64,
    /// Global `index` one past its last frame (`dataset_to_index`).
    pub to: i64,
    /// Chunk folder number of its data file (`data/chunk_index`).
    pub chunk: i64,
    /// File number of its data file within the chunk (`data/file_index`).
    pub file: i64,
    /// Index of its task in `meta/tasks.parquet`.
    pub task_index: i64,
    /// The robot session it comes from.
    pub session: i64,
}

/// `meta/episodes/chunk-000/file-000.parquet`.
pub fn episodes_batch(episodes: &[EpisodeMeta]) -> Result<RecordBatch> {
    let names = [
        "episode_index",
        "length",
        "dataset_from_index",
        "dataset_to_index",
        "data/chunk_index",
        "data/file_index",
        "task_index",
        SESSION,
    ];
    let mut b: Vec<Int64Builder> = names.iter().map(|_| Int64Builder::new()).collect();
    for e in episodes {
        let values = [
            e.episode_index,
            e.length,
            e.from,
            e.to,
            e.chunk,
            e.file,
            e.task_index,
            e.session,
        ];
        for (b, v) in b.iter_mut().zip(values) {
            b.append_value(v);
        }
    }
    Ok(RecordBatch::try_new(
        Arc::new(Schema::new(
            names
                .iter()
                .map(|n| Field::new(*n, DataType::Int64, false))
                .collect::<Vec<_>>(),
        )),
        b.into_iter()
            .map(|mut b| Arc::new(b.finish()) as ArrayRef)
            .collect(),
    )?)
}

/// One recorded request as replay reads it back.
#[derive(Clone, Debug)]
pub struct Recorded {
    /// The request as received, decoded (with the seed the server used).
    pub request: pb::InferRequest,
    /// The actions the server answered with.
    pub actions: Vec<f32>,
    /// The head that answered.
    pub head: String,
    /// Its version at the time.
    pub head_version: String,
    /// The robot session number.
    pub session: i64,
    /// The server's total time for the request, milliseconds.
    pub total_ms: f64,
    /// Wall-clock receipt time, milliseconds since the Unix epoch.
    pub received_unix_ms: i64,
    /// Global frame index in the recording.
    pub index: i64,
}

fn data_files(root: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let data = root.join("data");
    if !data.is_dir() {
        bail!(
            "{}: no data/ folder (not a recording made with `serve --record`?)",
            root.display()
        );
    }
    for chunk in std::fs::read_dir(&data)? {
        let chunk = chunk?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk)? {
            let f = f?.path();
            if f.extension().is_some_and(|x| x == "parquet") {
                out.push(f);
            }
        }
    }
    out.sort();
    Ok(out)
}

fn col<'a>(b: &'a RecordBatch, name: &str, file: &Path) -> Result<&'a ArrayRef> {
    b.column_by_name(name).with_context(|| {
        format!(
            "{}: no column `{name}` (not a recording made with `serve --record`?)",
            file.display()
        )
    })
}

/// Every recorded request under `root`, in the order the server received them.
pub fn read_recording(root: &Path) -> Result<Vec<Recorded>> {
    let mut out = Vec::new();
    for path in data_files(root)? {
        let f = File::open(&path).with_context(|| format!("cannot open {}", path.display()))?;
        let reader = ParquetRecordBatchReaderBuilder::try_new(f)
            .with_context(|| format!("{} is not a parquet file", path.display()))?
            .build()?;
        for b in reader {
            let b = b.with_context(|| format!("reading {}", path.display()))?;
            let req = col(&b, REQUEST, &path)?.as_binary::<i32>();
            let actions = col(&b, ACTIONS, &path)?.as_list::<i32>();
            let head = col(&b, HEAD, &path)?.as_string::<i32>();
            let version = col(&b, HEAD_VERSION, &path)?.as_string::<i32>();
            let session = col(&b, SESSION, &path)?.as_primitive::<Int64Type>();
            let total = col(&b, TOTAL_MS, &path)?.as_primitive::<Float64Type>();
            let received = col(&b, RECEIVED_UNIX_MS, &path)?.as_primitive::<Int64Type>();
            let index = col(&b, "index", &path)?.as_primitive::<Int64Type>();
            for i in 0..b.num_rows() {
                let request = pb::InferRequest::decode(req.value(i)).with_context(|| {
                    format!(
                        "{}: row {i}: the recorded request does not decode",
                        path.display()
                    )
                })?;
                let a = actions.value(i);
                out.push(Recorded {
                    request,
                    actions: a.as_primitive::<Float32Type>().values().to_vec(),
                    head: head.value(i).to_string(),
                    head_version: version.value(i).to_string(),
                    session: session.value(i),
                    total_ms: total.value(i),
                    received_unix_ms: received.value(i),
                    index: index.value(i),
                });
            }
        }
    }
    out.sort_by_key(|r| (r.received_unix_ms, r.index));
    Ok(out)
}

/// Encodes a request for `imle_vla.request`.
pub fn encode_request(req: &pb::InferRequest) -> Vec<u8> {
    req.encode_to_vec()
}

/// The data file path of file number `n` (LeRobot's `chunks_size` of 1000 files per chunk).
pub fn data_path(n: u64) -> (i64, i64, String) {
    let (chunk, file) = ((n / 1000) as i64, (n % 1000) as i64);
    (
        chunk,
        file,
        format!("data/chunk-{chunk:03}/file-{file:03}.parquet"),
    )
}
