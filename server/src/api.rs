//! The service's requests and answers as typed structs, and the OpenAPI document generated
//! from them (utoipa): what the handlers parse is what `/openapi.json` says.

use crate::engine::{Acted, MAX_ID_LEN};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::{OpenApi, ToSchema};

/// An episode id, as `engine::valid_episode_id` takes it.
const EPISODE_ID_PATTERN: &str = "^[A-Za-z0-9._~-]{1,128}$";
/// An instruction holds a character that is not Unicode White_Space (what the runtime trims).
const INSTRUCTION_PATTERN: &str =
    r"[^\t\n\u000b\f\r \u0085\u00a0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000]";

/// An optional field that, when present, holds a value: `null` is refused like any other
/// wrong type (the schema does not allow it, and `{"instruction": null}` must not pass for an
/// instruction).
fn present<'de, D, T>(d: D) -> Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de>,
{
    T::deserialize(d).map(Some)
}

/// A frame size: JSON Schema's integers include `64.0`, so an integral float is one too.
fn size<'de, D>(d: D) -> Result<Option<usize>, D::Error>
where
    D: serde::Deserializer<'de>,
{
    let n = serde_json::Number::deserialize(d)?;
    let v = n.as_u64().or_else(|| {
        n.as_f64()
            .filter(|f| f.fract() == 0.0 && *f >= 0.0)
            .map(|f| f as u64)
    });
    match v {
        Some(v) => Ok(Some(v as usize)),
        None => Err(serde::de::Error::custom(format!(
            "{n} is not a whole number of pixels"
        ))),
    }
}

/// A frame, inline.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = Image)]
pub struct ImageIn {
    pub format: ImageFormat,
    #[schema(nullable = false, minimum = 1, maximum = 4096)]
    #[serde(default, deserialize_with = "size")]
    pub width: Option<usize>,
    #[schema(nullable = false, minimum = 1, maximum = 4096)]
    #[serde(default, deserialize_with = "size")]
    pub height: Option<usize>,
    /// base64; rgb8 is height x width x 3 bytes and needs width and height.
    #[schema(format = Byte)]
    pub data: String,
}

#[derive(Deserialize, ToSchema, Clone, Copy)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    Png,
    Jpeg,
    Rgb8,
}

impl ImageFormat {
    pub fn name(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg => "jpeg",
            ImageFormat::Rgb8 => "rgb8",
        }
    }
}

/// `POST /act` as JSON. A new episode needs `instruction`; a running one needs `episode_id`.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = ActRequest)]
pub struct ActIn {
    /// Omit to start a new episode; an unknown id with an instruction starts it under that id.
    #[schema(nullable = false)]
    #[serde(default, deserialize_with = "present")]
    pub episode_id: Option<String>,
    /// Required when the episode is new.
    #[schema(nullable = false)]
    #[serde(default, deserialize_with = "present")]
    pub instruction: Option<String>,
    /// Required (a missing one is answered `missing_image`; `null` is refused like any other
    /// null field).
    #[schema(required = true, nullable = false)]
    #[serde(default, deserialize_with = "present")]
    pub image: Option<ImageIn>,
    /// Restart the episode (with this instruction, or its old one).
    #[serde(default)]
    pub reset: bool,
}

/// The `request` part of a multipart `/act` (the frame is the `image` part).
#[derive(Deserialize, ToSchema, Default)]
#[serde(deny_unknown_fields)]
#[schema(as = ActMultipartRequest)]
pub struct ActMeta {
    #[schema(nullable = false)]
    #[serde(default, deserialize_with = "present")]
    pub episode_id: Option<String>,
    #[schema(nullable = false)]
    #[serde(default, deserialize_with = "present")]
    pub instruction: Option<String>,
    #[serde(default)]
    pub reset: bool,
    /// The frame's size, checked against the decoded image when given.
    #[schema(nullable = false, minimum = 1, maximum = 4096)]
    #[serde(default, deserialize_with = "size")]
    pub width: Option<usize>,
    #[schema(nullable = false, minimum = 1, maximum = 4096)]
    #[serde(default, deserialize_with = "size")]
    pub height: Option<usize>,
}

/// A multipart `/act`: a PNG or JPEG `image` part and a JSON `request` part.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct ActMultipart {
    /// PNG or JPEG.
    #[schema(value_type = String, format = Binary, content_media_type = "image/png")]
    image: Vec<u8>,
    request: ActMeta,
}

/// `POST /v1/episodes`.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = CreateEpisodeRequest)]
pub struct CreateIn {
    pub instruction: String,
    /// Chosen by the client (a balancer hashes it), or assigned.
    #[schema(nullable = false)]
    #[serde(default, deserialize_with = "present")]
    pub episode_id: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct CreatedEpisode {
    pub episode_id: String,
}

/// One action of the chunk, with its geometry.
#[derive(Serialize, ToSchema)]
pub struct ActionOut {
    #[schema(example = "forward_25")]
    pub name: String,
    /// Metres moved along the heading (forward actions).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub forward_m: Option<f32>,
    /// Counter-clockwise positive: left_30 is 30, right_30 is -30 (turns).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub turn_deg: Option<f32>,
}

#[derive(Serialize, ToSchema)]
pub struct ProgressOut {
    /// The PRM's progress: the prefix of the instruction it judges done.
    pub text: String,
    pub tokens: usize,
}

#[derive(Serialize, ToSchema)]
pub struct TimingOut {
    pub vision: f64,
    pub prm: f64,
    pub pgvla: f64,
    pub total: f64,
}

/// The actions to execute.
#[derive(Serialize, ToSchema)]
pub struct ActResponse {
    pub episode_id: String,
    pub step: usize,
    pub actions: Vec<ActionOut>,
    pub progress: ProgressOut,
    pub timing_ms: TimingOut,
}

impl ActResponse {
    pub fn new(a: &Acted) -> ActResponse {
        let actions = a
            .output
            .actions
            .iter()
            .map(|c| {
                let spec = pthink_runtime::ACTIONS.iter().find(|s| s.name == c.name);
                let (f, t) = spec.map_or((0.0, 0.0), |s| (s.forward_m, s.turn_deg));
                ActionOut {
                    name: c.name.clone(),
                    forward_m: (f != 0.0).then_some(f),
                    turn_deg: (t != 0.0).then_some(t),
                }
            })
            .collect();
        let t = &a.output.timings;
        ActResponse {
            episode_id: a.episode_id.clone(),
            step: a.step,
            actions,
            progress: ProgressOut {
                text: a.output.progress.text.clone(),
                tokens: a.output.progress.tokens,
            },
            timing_ms: TimingOut {
                vision: t.vision_ms,
                prm: t.prm_ms,
                pgvla: t.pgvla_ms,
                total: t.total_ms,
            },
        }
    }
}

#[derive(Serialize, ToSchema)]
pub struct ErrorBody {
    /// Machine-readable, e.g. `unknown_episode`.
    pub code: String,
    pub message: String,
}

/// Every error answer.
#[derive(Serialize, ToSchema)]
#[schema(as = Error)]
pub struct ErrorOut {
    pub error: ErrorBody,
}

/// The answers both `/act` routes share beyond their own 400 and 404.
#[derive(utoipa::IntoResponses)]
#[allow(dead_code)] // documentation only: the answers are built by the handlers and `ApiError`
pub enum StepAnswers {
    #[response(status = 200, description = "The actions to execute")]
    Acted(ActResponse),
    #[response(status = 401, description = "unauthorized (bearer token)")]
    Unauthorized(ErrorOut),
    #[response(status = 409, description = "episode_busy")]
    Busy(ErrorOut),
    #[response(status = 413, description = "payload_too_large")]
    TooLarge(ErrorOut),
    #[response(
        status = 503,
        description = "overloaded (queue full; see Retry-After) or shutting_down"
    )]
    Overloaded(ErrorOut),
    #[response(status = 504, description = "timeout")]
    Timeout(ErrorOut),
}

#[derive(Serialize, ToSchema)]
pub struct Health {
    #[schema(example = "ok")]
    pub status: String,
}

#[derive(Serialize, ToSchema)]
pub struct Parameters {
    pub prm: usize,
    pub pgvla: usize,
}

/// The model served.
#[derive(Serialize, ToSchema)]
pub struct ModelInfo {
    pub preset: String,
    pub precision: String,
    pub image_size: usize,
    pub chunk: usize,
    pub executed: usize,
    pub window: usize,
    pub history: Value,
    pub vocab_size: usize,
    /// Tokens of the longest instruction this model takes.
    pub max_instruction_tokens: usize,
    pub parameters: Parameters,
    pub actions: Vec<String>,
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "pthink",
        description = "Progress-Think vision-language navigation agent over HTTP. POST /act with a frame; the answer holds the next actions, the PRM's progress text and timings. Each episode's caches live in a server-side session between calls."
    ),
    paths(
        crate::act,
        crate::episode_act,
        crate::create_episode,
        crate::delete_episode,
        crate::model,
        crate::healthz,
        crate::metrics,
        crate::openapi_json
    ),
    components(schemas(ActMeta, ActResponse))
)]
struct ApiDoc;

/// The OpenAPI document for a server whose model takes instructions of up to `max_tokens`
/// tokens. What utoipa's derive cannot state is added here, once for the three requests that
/// carry an instruction and an episode id (their patterns and lengths): a new episode needs an
/// instruction and a running one an id (`anyOf` on the `/act` requests), a frame's width and
/// height come together and rgb8 needs them, and the served model's token limit (JSON Schema
/// has no way to count tokens, so it is stated in words).
pub fn openapi(max_tokens: usize) -> Value {
    let mut doc = serde_json::to_value(ApiDoc::openapi()).unwrap_or(Value::Null);
    let schemas = &mut doc["components"]["schemas"];
    for name in ["ActRequest", "ActMultipartRequest", "CreateEpisodeRequest"] {
        let s = &mut schemas[name];
        let instruction = &mut s["properties"]["instruction"];
        instruction["minLength"] = 1.into();
        instruction["pattern"] = INSTRUCTION_PATTERN.into();
        instruction["description"] = format!(
            "At most {max_tokens} tokens (the served model's limit; 400 bad_instruction beyond it)"
        )
        .into();
        let id = &mut s["properties"]["episode_id"];
        id["pattern"] = EPISODE_ID_PATTERN.into();
        id["maxLength"] = MAX_ID_LEN.into();
        if name != "CreateEpisodeRequest" {
            s["anyOf"] = serde_json::json!([
                {"required": ["instruction"]},
                {"required": ["episode_id"]}
            ]);
        }
    }
    // The multipart body has exactly its two parts.
    schemas["ActMultipart"]["additionalProperties"] = false.into();
    // `/v1/episodes/{id}/act` carries the id in its path, so its bodies need neither field:
    // copies of the `/act` requests without the anyOf.
    for (from, to) in [
        ("ActRequest", "EpisodeActRequest"),
        ("ActMultipartRequest", "EpisodeActMultipartRequest"),
        ("ActMultipart", "EpisodeActMultipart"),
    ] {
        let mut s = schemas[from].clone();
        if let Some(o) = s.as_object_mut() {
            o.remove("anyOf");
        }
        if let Some(p) = s["properties"].as_object_mut() {
            p.remove("episode_id");
        }
        schemas[to] = s;
    }
    schemas["EpisodeActMultipart"]["properties"]["request"] =
        serde_json::json!({"$ref": "#/components/schemas/EpisodeActMultipartRequest"});
    // A running episode named in the path needs only its frame: the request part is optional
    // there (on `/act` a missing one leaves neither an instruction nor an id).
    schemas["EpisodeActMultipart"]["required"] = serde_json::json!(["image"]);
    // Give both sizes or neither; rgb8 needs them.
    for name in ["Image", "ActMultipartRequest", "EpisodeActMultipartRequest"] {
        schemas[name]["dependentRequired"] =
            serde_json::json!({"width": ["height"], "height": ["width"]});
    }
    schemas["Image"]["if"] = serde_json::json!({"properties": {"format": {"const": "rgb8"}}});
    schemas["Image"]["then"] = serde_json::json!({"required": ["width", "height"]});
    let content = &mut doc["paths"]["/v1/episodes/{id}/act"]["post"]["requestBody"]["content"];
    content["application/json"]["schema"] =
        serde_json::json!({"$ref": "#/components/schemas/EpisodeActRequest"});
    content["multipart/form-data"]["schema"] =
        serde_json::json!({"$ref": "#/components/schemas/EpisodeActMultipart"});
    let path_id = &mut doc["paths"]["/v1/episodes/{id}/act"]["post"]["parameters"][0]["schema"];
    path_id["pattern"] = EPISODE_ID_PATTERN.into();
    path_id["maxLength"] = MAX_ID_LEN.into();
    doc
}
