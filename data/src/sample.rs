//! One distillation sample as the student sees it (paper eq. 4: images, command, past states, and the
//! reflective reasoning R^ref): the frame read back from its shard, its tiles, and the token ids of
//! the prompt and of the answer (the reasoning followed by `<|im_end|>`).

use std::io::{Seek, SeekFrom};
use std::path::Path;

use crate::frame::E2eFrame;
use crate::inputs::{frame_inputs, InputOptions, ModelInputs};
use crate::reasoning::ReasoningRecord;
use crate::tfrecord::TfRecordReader;
use crate::tokenizer::{answer_text, ChatPrompt, ChatTokenizer, PromptImage};
use crate::{DataError, Result};

/// The system turn of the student prompt.
pub const STUDENT_SYSTEM: &str = "You are a driving assistant.";

/// The frame stored at byte `offset` of TFRecord `shard` (the reasoning set records both).
pub fn read_frame_at(shard: &Path, offset: u64) -> Result<E2eFrame> {
    let mut f = std::fs::File::open(shard).map_err(|e| DataError::io(shard, e))?;
    f.seek(SeekFrom::Start(offset)).map_err(|e| DataError::io(shard, e))?;
    let mut r = TfRecordReader::new(std::io::BufReader::new(f), shard);
    let rec = r
        .next_record()
        .map_err(|e| match e {
            DataError::Corrupt { file, offset: o, what } => DataError::Corrupt { file, offset: o + offset, what },
            e => e,
        })?
        .ok_or_else(|| DataError::Corrupt { file: shard.into(), offset, what: "no record at this offset (end of file)".into() })?;
    E2eFrame::decode(&rec.data).map_err(|source| DataError::Decode { file: shard.into(), offset, source })
}

/// The frame a reasoning record was made from, checked to be that frame.
pub fn record_frame(rec: &ReasoningRecord) -> Result<E2eFrame> {
    let frame = read_frame_at(Path::new(&rec.shard), rec.offset)?;
    if frame.name != rec.frame {
        return Err(DataError::BadInput {
            what: format!("reasoning record for frame {:?}", rec.frame),
            message: format!("{} at offset {} holds frame {:?}: the shard changed after the reasoning set was made", rec.shard, rec.offset, frame.name),
        });
    }
    Ok(frame)
}

/// The student's question: the command and the recent motion, then the task. No future in it.
pub fn student_prompt(inputs: &ModelInputs, opts: &InputOptions) -> ChatPrompt {
    let [x0, y0, ..] = inputs.past[11];
    let [x1, y1, ..] = inputs.past[15];
    let question = format!(
        "Intent: {}. Speed {:.1} m/s; moved {:.1} m in the last second. Describe the scene and plan the next 5 seconds.",
        inputs.intent.name(),
        inputs.init_speed(),
        ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt()
    );
    ChatPrompt {
        system: Some(STUDENT_SYSTEM.into()),
        images: opts.cameras.iter().zip(&inputs.tiles_per_camera).map(|(c, &tiles)| PromptImage { label: c.name(), tiles }).collect(),
        question,
    }
}

/// A sample ready for a model.
pub struct StudentSample {
    pub id: String,
    pub inputs: ModelInputs,
    pub prompt_ids: Vec<i64>,
    /// The reasoning and `<|im_end|>`: the tokens the losses are over.
    pub answer_ids: Vec<i64>,
}

/// Build the sample of a reasoning record: read its frame, tile it, tokenize prompt and answer.
pub fn student_sample(rec: &ReasoningRecord, tok: &ChatTokenizer, opts: &InputOptions) -> Result<StudentSample> {
    let inputs = frame_inputs(&record_frame(rec)?, opts)?;
    let prompt_ids = tok.encode_prompt(&student_prompt(&inputs, opts))?.into_iter().map(i64::from).collect();
    let answer_ids = tok.encode(&answer_text(&rec.reasoning))?.into_iter().map(i64::from).collect();
    Ok(StudentSample { id: rec.frame.clone(), inputs, prompt_ids, answer_ids })
}

/// The RealNum-Decoder's question: the student's, followed by the reasoning it is to turn into
/// waypoints (paper eq. 6: R_T with the images, the command and the state history).
pub fn decoder_prompt(inputs: &ModelInputs, opts: &InputOptions, reasoning: Option<&str>) -> ChatPrompt {
    let mut p = student_prompt(inputs, opts);
    if let Some(r) = reasoning {
        p.question = format!("{}\nReasoning: {}", p.question, r.trim());
    }
    p
}

/// A frame as the decoder takes it: inputs (tiles, past states, the expert future, raters) and the
/// prompt's token ids; the decoder adds `[STATE]` and `[ACTION]` after them.
pub struct DecoderSample {
    pub id: String,
    pub inputs: ModelInputs,
    pub prompt_ids: Vec<i64>,
}

impl DecoderSample {
    /// The expert trajectory, which training needs; an error naming the frame where it has none.
    pub fn expert(&self) -> Result<[[f32; 2]; 20]> {
        self.inputs.future.ok_or_else(|| DataError::BadInput { what: format!("frame {:?}", self.id), message: "has no future_states (a test-split frame?): the decoder trains on frames with the expert trajectory".into() })
    }
}

/// Build the decoder sample of a reasoning record (test-split frames, without an expert trajectory,
/// too: they can be predicted, not trained on; [`DecoderSample::expert`] says so).
/// `with_reasoning = false` leaves the reasoning out of the prompt (the paper's Direct Prediction).
pub fn decoder_sample(rec: &ReasoningRecord, tok: &ChatTokenizer, opts: &InputOptions, with_reasoning: bool) -> Result<DecoderSample> {
    let inputs = frame_inputs(&record_frame(rec)?, opts)?;
    let prompt_ids = tok.encode_prompt(&decoder_prompt(&inputs, opts, with_reasoning.then_some(rec.reasoning.as_str())))?.into_iter().map(i64::from).collect();
    Ok(DecoderSample { id: rec.frame.clone(), inputs, prompt_ids })
}
