//! Triton's `model_configuration` and `statistics` extensions of the Open Inference Protocol:
//! `GET /v2/models/{m}/config`, `/v2/models/{m}/stats`, `/v2/models/stats` and the gRPC
//! `ModelConfig` / `ModelStatistics` RPCs. Both transports answer from the same protobuf
//! messages (Triton's field names and numbers); REST renders them as Triton's JSON.

use axum::extract::{Path, State};
use axum::Json;
use serde_json::{json, Value};

use super::engine::Engine;
use super::error::ApiError;
use super::oip::{check_model, input_specs, output_specs, TensorSpec, MODEL_VERSION, PLATFORM};
use super::oip_rest::ModelPath;
use super::proto::inference as pb;
use super::sessions::SessionSettings;
use super::statistics::{InferenceStatistics, Tally};
use super::AppState;

/// Triton's name of an OIP datatype.
fn data_type(datatype: &str) -> pb::DataType {
    match datatype {
        "UINT8" => pb::DataType::TypeUint8,
        "FP32" => pb::DataType::TypeFp32,
        "BYTES" => pb::DataType::TypeString,
        _ => pb::DataType::TypeInvalid,
    }
}

/// A tensor's dims without the batch dimension (Triton's convention when `max_batch_size` > 0),
/// and, for a tensor that is only the batch dimension, the reshape Triton uses for it.
fn dims(shape: &[i64]) -> (Vec<i64>, Option<pb::ModelTensorReshape>) {
    match &shape[1..] {
        [] => (vec![1], Some(pb::ModelTensorReshape { shape: vec![] })),
        rest => (rest.to_vec(), None),
    }
}

/// The served model's configuration, from what the engine and the session store run with.
pub fn model_config(engine: &Engine, sessions: SessionSettings) -> pb::ModelConfig {
    let info = engine.info();
    let settings = engine.settings();
    let max_batch = settings.max_batch as i32;
    let input = input_specs()
        .into_iter()
        .map(|(name, datatype, shape): TensorSpec| {
            let (dims, reshape) = dims(&shape);
            pb::ModelInput {
                name: name.into(),
                data_type: data_type(datatype).into(),
                dims,
                reshape,
                // Only the frames are required; EGO and COMMAND default.
                optional: name != "FRAMES",
            }
        })
        .collect();
    let output = output_specs(info)
        .into_iter()
        .map(|(name, datatype, shape)| pb::ModelOutput {
            name: name.into(),
            data_type: data_type(datatype).into(),
            dims: dims(&shape).0,
        })
        .collect();
    // Triton's scheduling is a oneof. The sequence batcher's `oldest` strategy is the one that
    // describes this server: requests of different sequences (and stateless ones) batch
    // together as the dynamic batcher batches, with the same preferred size and delay.
    let oldest = pb::model_sequence_batching::StrategyOldest {
        max_candidate_sequences: sessions.max_sessions.min(i32::MAX as usize) as i32,
        preferred_batch_size: vec![max_batch],
        max_queue_delay_microseconds: settings.batch_window.as_micros() as u64,
        preserve_ordering: false,
    };
    let sequence = pb::ModelSequenceBatching {
        strategy_choice: Some(pb::model_sequence_batching::StrategyChoice::Oldest(oldest)),
        max_sequence_idle_microseconds: sessions.ttl.as_micros() as u64,
    };
    let parameters = [
        ("preset", info.preset.clone()),
        ("trained", info.trained.to_string()),
        ("source", info.source.clone()),
        ("history_frames", info.history_frames.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), pb::ModelParameter { string_value: v }))
    .collect();
    pb::ModelConfig {
        name: info.name.clone(),
        platform: PLATFORM.into(),
        backend: "unidwm".into(),
        version_policy: Some(pb::ModelVersionPolicy {
            policy_choice: Some(pb::model_version_policy::PolicyChoice::Latest(
                pb::model_version_policy::Latest { num_versions: 1 },
            )),
        }),
        max_batch_size: max_batch,
        input,
        output,
        scheduling_choice: Some(pb::model_config::SchedulingChoice::SequenceBatching(
            sequence,
        )),
        // One engine thread owns the model.
        instance_group: vec![pb::ModelInstanceGroup {
            name: info.name.clone(),
            count: 1,
            kind: pb::model_instance_group::Kind::Cpu.into(),
        }],
        parameters,
    }
}

fn duration(t: Tally) -> Option<pb::StatisticDuration> {
    Some(pb::StatisticDuration {
        count: t.count,
        ns: t.ns,
    })
}

/// The model's statistics. Inputs are decoded before the engine queue and outputs encoded
/// after it, so `compute_input` / `compute_output` stay empty; `compute_infer` is the rest.
pub fn model_statistics(engine: &Engine) -> pb::ModelStatistics {
    let s: InferenceStatistics = engine.statistics();
    let none = Tally::default();
    pb::ModelStatistics {
        name: engine.info().name.clone(),
        version: MODEL_VERSION.into(),
        last_inference: s.last_inference_ms,
        inference_count: s.inference_count,
        execution_count: s.execution_count,
        inference_stats: Some(pb::InferStatistics {
            success: duration(s.success),
            fail: duration(s.fail),
            queue: duration(s.queue),
            compute_input: duration(none),
            compute_infer: duration(s.compute_infer),
            compute_output: duration(none),
            cache_hit: duration(none),
            cache_miss: duration(none),
        }),
        batch_stats: s
            .batches
            .iter()
            .map(|(&batch_size, &t)| pb::InferBatchStatistics {
                batch_size,
                compute_input: duration(none),
                compute_infer: duration(t),
                compute_output: duration(none),
            })
            .collect(),
    }
}

/// The statistics of `name` (all models when empty, as Triton answers), 404 for another model.
pub fn statistics(
    engine: &Engine,
    name: &str,
    version: &str,
) -> Result<pb::ModelStatisticsResponse, ApiError> {
    if !name.is_empty() {
        check_model(name, version)?;
    }
    Ok(pb::ModelStatisticsResponse {
        model_stats: vec![model_statistics(engine)],
    })
}

fn type_name(t: i32) -> &'static str {
    pb::DataType::try_from(t).map_or("TYPE_INVALID", |t| t.as_str_name())
}

/// Triton's JSON form of a model configuration.
pub fn config_json(c: &pb::ModelConfig) -> Value {
    let inputs: Vec<Value> = c
        .input
        .iter()
        .map(|i| {
            let mut v = json!({"name": i.name, "data_type": type_name(i.data_type),
                "dims": i.dims, "optional": i.optional});
            if let Some(r) = &i.reshape {
                v["reshape"] = json!({"shape": r.shape});
            }
            v
        })
        .collect();
    let outputs: Vec<Value> = c
        .output
        .iter()
        .map(|o| json!({"name": o.name, "data_type": type_name(o.data_type), "dims": o.dims}))
        .collect();
    let mut v = json!({
        "name": c.name,
        "platform": c.platform,
        "backend": c.backend,
        "version_policy": {"latest": {"num_versions": 1}},
        "max_batch_size": c.max_batch_size,
        "input": inputs,
        "output": outputs,
        "instance_group": c.instance_group.iter().map(|g| json!({
            "name": g.name, "count": g.count,
            "kind": pb::model_instance_group::Kind::try_from(g.kind)
                .map_or("KIND_AUTO", |k| k.as_str_name()),
        })).collect::<Vec<_>>(),
        "parameters": c.parameters.iter()
            .map(|(k, p)| (k.clone(), json!({"string_value": p.string_value})))
            .collect::<serde_json::Map<_, _>>(),
    });
    use pb::model_config::SchedulingChoice;
    use pb::model_sequence_batching::StrategyChoice;
    match &c.scheduling_choice {
        Some(SchedulingChoice::SequenceBatching(s)) => {
            let mut seq =
                json!({"max_sequence_idle_microseconds": s.max_sequence_idle_microseconds});
            if let Some(StrategyChoice::Oldest(o)) = &s.strategy_choice {
                seq["oldest"] = json!({
                    "max_candidate_sequences": o.max_candidate_sequences,
                    "preferred_batch_size": o.preferred_batch_size,
                    "max_queue_delay_microseconds": o.max_queue_delay_microseconds,
                    "preserve_ordering": o.preserve_ordering,
                });
            }
            v["sequence_batching"] = seq;
        }
        Some(SchedulingChoice::DynamicBatching(d)) => {
            v["dynamic_batching"] = json!({
                "preferred_batch_size": d.preferred_batch_size,
                "max_queue_delay_microseconds": d.max_queue_delay_microseconds,
                "preserve_ordering": d.preserve_ordering,
            });
        }
        None => {}
    }
    v
}

/// Triton's JSON form of the statistics.
pub fn statistics_json(r: &pb::ModelStatisticsResponse) -> Value {
    let d = |t: &Option<pb::StatisticDuration>| {
        let t = t.unwrap_or_default();
        json!({"count": t.count, "ns": t.ns})
    };
    let models: Vec<Value> = r
        .model_stats
        .iter()
        .map(|m| {
            let s = m.inference_stats.unwrap_or_default();
            json!({
                "name": m.name,
                "version": m.version,
                "last_inference": m.last_inference,
                "inference_count": m.inference_count,
                "execution_count": m.execution_count,
                "inference_stats": {
                    "success": d(&s.success), "fail": d(&s.fail), "queue": d(&s.queue),
                    "compute_input": d(&s.compute_input), "compute_infer": d(&s.compute_infer),
                    "compute_output": d(&s.compute_output), "cache_hit": d(&s.cache_hit),
                    "cache_miss": d(&s.cache_miss),
                },
                "batch_stats": m.batch_stats.iter().map(|b| json!({
                    "batch_size": b.batch_size,
                    "compute_input": d(&b.compute_input),
                    "compute_infer": d(&b.compute_infer),
                    "compute_output": d(&b.compute_output),
                })).collect::<Vec<_>>(),
            })
        })
        .collect();
    json!({ "model_stats": models })
}

/// `GET /v2/models/{name}[/versions/{version}]/config`
pub async fn config_handler(
    State(state): State<AppState>,
    Path(model): Path<ModelPath>,
) -> Result<Json<Value>, ApiError> {
    check_model(&model.name, &model.version)?;
    let config = model_config(state.engine()?, state.sessions.settings());
    Ok(Json(config_json(&config)))
}

/// `GET /v2/models/{name}[/versions/{version}]/stats`
pub async fn stats_handler(
    State(state): State<AppState>,
    Path(model): Path<ModelPath>,
) -> Result<Json<Value>, ApiError> {
    let stats = statistics(state.engine()?, &model.name, &model.version)?;
    Ok(Json(statistics_json(&stats)))
}

/// `GET /v2/models/stats`: every model's (this server's one).
pub async fn all_stats_handler(State(state): State<AppState>) -> Result<Json<Value>, ApiError> {
    let stats = statistics(state.engine()?, "", "")?;
    Ok(Json(statistics_json(&stats)))
}

/// The extensions' REST routes, merged into the HTTP router.
pub fn routes() -> axum::Router<AppState> {
    use axum::routing::get;
    axum::Router::new()
        .route("/v2/models/stats", get(all_stats_handler))
        .route("/v2/models/{name}/config", get(config_handler))
        .route("/v2/models/{name}/stats", get(stats_handler))
        .route(
            "/v2/models/{name}/versions/{version}/config",
            get(config_handler),
        )
        .route(
            "/v2/models/{name}/versions/{version}/stats",
            get(stats_handler),
        )
}
