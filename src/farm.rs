//! Render-farm jobs for a chunked run: an Open Job Description (2023-09) job template (what AWS
//! Deadline Cloud executes, and `openjd run` locally) and an OpenCue job spec (cjsl XML 1.15).
//!
//! A run split into chunks is a chain: chunk k continues from the checkpoint chunk k−1 wrote, so
//! chunk k must start after chunk k−1 finished. Neither farm orders the tasks of one step (Open
//! Job Description: tasks are independent and Deadline Cloud runs them in parallel) or the frames
//! of one layer (OpenCue), so **every chunk is its own step / layer**, chained by step
//! dependencies (OpenCue: `LAYER_ON_LAYER`). The last step is named `Flakes`, so
//! `openjd run job.yaml --step Flakes --run-dependencies` runs the whole chain in order.
//!
//! With `--target-count`, a `Calibrate` step (OpenCue: layer `calibrate`) comes first: `fireflakes
//! calibrate` over the whole frame list writes `CHECKPOINT/calibration.json`, and every chunk
//! takes its amount from it (`run --amount-from`), so the calibration pass runs once.
//!
//! Every chunk runs the *same* command — `fireflakes run … --frames LIST --chunk K/N` — and
//! fireflakes splits the list into N contiguous parts itself: the frame list stays editable at
//! submission (the `Frames` job parameter) and the checkpoint key (which records the whole list)
//! is the same for every chunk. Chunk 1 starts from scratch; chunks 2..N pass `--resume`, which
//! fails (exit 2, "no checkpoint for frame N in DIR") rather than restart when the checkpoint is
//! not there, so a worker without the shared checkpoint folder fails its task instead of writing
//! wrong frames. A retried chunk continues after the last frame it wrote.
//!
//! Arguments travel as a command and an argument list, never as a script: Open Job Description
//! runs actions as `exec` of single-quoted words, so `$F4` and `####` reach fireflakes unexpanded;
//! OpenCue runs `<cmd>` through a shell, so every word is single-quoted. Arguments that the farm
//! itself would rewrite are refused: `{{`/`}}` (Open Job Description format strings), `#NAME#`
//! tokens (OpenCue's per-frame substitutions) and `!` (csh history expansion inside quotes).

use crate::error::{Error, Result};

/// The most chunk steps (and, with wedges, steps in all) a job may have: `openjd run` recurses
/// once per chained step (it fails at about 1,000) and OpenCue allows 1,000 layers.
pub const MAX_STEPS: usize = 500;

/// Which run setting a wedge varies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WedgeSetting {
    Amount,
    Seed,
}

impl WedgeSetting {
    pub fn name(&self) -> &'static str {
        match self {
            WedgeSetting::Amount => "amount",
            WedgeSetting::Seed => "seed",
        }
    }
}

/// Independent runs that differ in one setting, each into its own folder.
#[derive(Clone, Debug, PartialEq)]
pub struct Wedge {
    pub setting: WedgeSetting,
    /// The values as given (each is checked: amounts in [0, 1], seeds unsigned integers).
    pub values: Vec<String>,
}

impl Wedge {
    /// Parse `amount=0.05,0.1,0.2` or `seed=1,2,3`.
    pub fn parse(s: &str) -> Result<Wedge> {
        let bad = |m: String| Error::param("wedge", format!("{s:?}: {m}"));
        let (k, v) = s
            .split_once('=')
            .ok_or_else(|| bad("expected amount=A,B,… or seed=A,B,…".into()))?;
        let setting = match k.trim() {
            "amount" => WedgeSetting::Amount,
            "seed" => WedgeSetting::Seed,
            other => return Err(bad(format!("{other:?} cannot be wedged (amount or seed)"))),
        };
        let values: Vec<String> = v.split(',').map(|x| x.trim().to_string()).collect();
        if values.len() < 2 {
            return Err(bad("a wedge needs at least two values".into()));
        }
        for x in &values {
            let ok = match setting {
                WedgeSetting::Amount => x.parse::<f32>().is_ok_and(|a| (0.0..=1.0).contains(&a)),
                WedgeSetting::Seed => x.parse::<u64>().is_ok(),
            };
            if !ok {
                return Err(bad(format!(
                    "{x:?} is not a {}",
                    match setting {
                        WedgeSetting::Amount => "number in [0, 1]",
                        WedgeSetting::Seed => "seed (unsigned integer)",
                    }
                )));
            }
        }
        let mut seen = values.clone();
        seen.sort();
        seen.dedup();
        if seen.len() != values.len() {
            return Err(bad("a value appears twice".into()));
        }
        Ok(Wedge { setting, values })
    }

    /// The folder (and step-name) label of value `v`: `amount-0.05`.
    pub fn label(&self, v: &str) -> String {
        format!("{}-{v}", self.setting.name())
    }
}

/// How the births of the run are set.
#[derive(Clone, Debug, PartialEq)]
pub enum Births {
    /// `--amount TH`.
    Amount(f32),
    /// Keyframed `--amount 'F:V,…'` (the text `Keys` displays, which parses back to the same
    /// values): keys are in absolute frames, so every chunk passes the same text and each frame
    /// gets the amount it gets in one run.
    Keyed(String),
    /// `--target-count N`: a Calibrate step (OpenCue: layer) runs `fireflakes calibrate` once over
    /// the whole frame list and writes `CHECKPOINT/calibration.json`; every chunk reads the amount
    /// from it (`run --amount-from`).
    TargetCount(u64),
}

/// The run a job chunks, taken from the run's own (already validated) arguments.
#[derive(Clone, Debug, PartialEq)]
pub struct FarmRun {
    pub input: String,
    pub output: String,
    pub checkpoint: String,
    /// The frame list as the user wrote it (the `Frames` parameter's default).
    pub frames_text: String,
    /// The frames it resolves to.
    pub frames: Vec<i64>,
    pub births: Births,
    pub seed: u64,
    /// Every other argument of the run, passed to each chunk verbatim.
    pub rest: Vec<String>,
    /// The part of `rest` that `fireflakes calibrate` takes (the input's and the neural method's
    /// settings, `--time-scale`): the Calibrate step's arguments.
    pub calibrate_rest: Vec<String>,
}

/// The calibration file of a chain, inside its checkpoint folder.
pub const CALIBRATION_FILE: &str = "calibration.json";

/// A chunked run, optionally wedged.
#[derive(Clone, Debug, PartialEq)]
pub struct FarmJob {
    pub name: String,
    pub run: FarmRun,
    pub chunks: u32,
    pub wedge: Option<Wedge>,
}

/// OpenCue's spec header fields (OpenCue specs have no submission-time parameters: values are
/// fixed in the spec).
#[derive(Clone, Debug, PartialEq)]
pub struct CueOptions {
    /// The fireflakes executable on the render nodes.
    pub executable: String,
    pub facility: String,
    pub show: String,
    pub shot: String,
    /// Not root: Cuebot refuses jobs launched as root or uid 0.
    pub user: String,
    pub uid: u32,
}

/// A frame list as ranges: `1-3,7,9-10`.
pub fn frame_ranges(frames: &[i64]) -> String {
    let mut out = Vec::new();
    let mut i = 0;
    while i < frames.len() {
        let mut j = i;
        while j + 1 < frames.len() && frames[j + 1] == frames[j] + 1 {
            j += 1;
        }
        out.push(if i == j {
            frames[i].to_string()
        } else {
            format!("{}-{}", frames[i], frames[j])
        });
        i = j + 1;
    }
    out.join(",")
}

impl FarmJob {
    /// Check what both generators need: chunk count, the step cap, the wedge against the run.
    pub fn validate(&self) -> Result<()> {
        let n = self.run.frames.len();
        if self.chunks < 1 {
            return Err(Error::param("chunks", "must be at least 1"));
        }
        if self.chunks as usize > n {
            return Err(Error::param(
                "chunks",
                format!(
                    "{} chunks for {n} frame(s): at most one chunk per frame",
                    self.chunks
                ),
            ));
        }
        let chains = self.wedge.as_ref().map_or(1, |w| w.values.len());
        let calibrate = usize::from(matches!(self.run.births, Births::TargetCount(_)));
        let steps = (self.chunks as usize + calibrate) * chains + usize::from(chains > 1);
        if steps > MAX_STEPS {
            return Err(Error::param(
                "chunks",
                format!(
                    "{steps} steps ({} chunk(s) × {chains} chain(s)); a farm job takes at most {MAX_STEPS}: use a larger --chunk-size",
                    self.chunks
                ),
            ));
        }
        if let (Some(w), Births::TargetCount(_)) = (&self.wedge, &self.run.births) {
            if w.setting == WedgeSetting::Amount {
                return Err(Error::param(
                    "wedge",
                    "an amount wedge sets --amount; the run has --target-count",
                ));
            }
        }
        if self.name.trim().is_empty() {
            return Err(Error::param("name", "must not be empty"));
        }
        Ok(())
    }

    fn all_args(&self) -> Vec<&str> {
        let r = &self.run;
        let mut v = vec![
            r.input.as_str(),
            &r.output,
            &r.checkpoint,
            &r.frames_text,
            &self.name,
        ];
        v.extend(r.rest.iter().map(String::as_str));
        v
    }

    /// The arguments of `fireflakes calibrate` writing `checkpoint/calibration.json` (for a Calibrate
    /// step), with `seed` and `target` as the job writes them.
    fn calibrate_args(
        &self,
        input: &str,
        frames: &str,
        target: &str,
        seed: &str,
        checkpoint: &str,
    ) -> Vec<String> {
        let mut a: Vec<String> = [
            "--progress",
            "plain",
            "calibrate",
            "--input",
            input,
            "--frames",
            frames,
            "--target-count",
            target,
            "--seed",
            seed,
            "--output",
            &format!("{checkpoint}/{CALIBRATION_FILE}"),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        a.extend(self.run.calibrate_rest.iter().cloned());
        a
    }

    /// The chunk's step (or layer) name.
    fn chunk_label(&self, k: u32) -> String {
        format!("chunk {k}/{}", self.chunks)
    }
}

/// A YAML scalar: a JSON string is a valid YAML double-quoted scalar.
fn y(s: &str) -> String {
    serde_json::to_string(s).expect("a string serialises")
}

/// A step's `script` block running the tool with `args` (one list item per argument, no shell).
fn run_script<S: AsRef<str>>(args: &[S]) -> String {
    let args: Vec<String> = args.iter().map(|a| y(a.as_ref())).collect();
    format!(
        "    script:\n      actions:\n        onRun:\n          command: \"{{{{Param.Fireflakes}}}}\"\n          args: [{}]",
        args.join(", ")
    )
}

fn refuse(args: &[&str], bad: impl Fn(&str) -> Option<String>) -> Result<()> {
    for a in args {
        if let Some(why) = bad(a) {
            return Err(Error::param("run", format!("argument {a:?}: {why}")));
        }
    }
    Ok(())
}

/// The Open Job Description (jobtemplate-2023-09) template of `job`, as YAML. It needs no
/// extension (`openjd check --extensions ""` passes). PATH parameters have no default (a default
/// must be relative to the template's folder): give them at submission, e.g. `openjd run job.yaml
/// --step Flakes --run-dependencies -p InputPattern=… -p OutputPattern=… -p CheckpointDir=…`.
pub fn openjd_template(job: &FarmJob) -> Result<String> {
    job.validate()?;
    refuse(&job.all_args(), |a| {
        (a.contains("{{") || a.contains("}}")).then(|| {
            "contains {{ or }}, which Open Job Description reads as a format string (it has no escape)"
                .to_string()
        })
    })?;
    let r = &job.run;
    let mut t = String::new();
    let push = |t: &mut String, s: &str| {
        t.push_str(s);
        t.push('\n');
    };
    push(&mut t, "specificationVersion: jobtemplate-2023-09");
    push(&mut t, &format!("name: {}", y(&job.name)));
    push(
        &mut t,
        &format!(
            "description: {}",
            y(&format!(
                "fireflakes run in {} chunk(s){}: chunk k resumes from the checkpoint chunk k-1 wrote, so the chunks are steps chained by dependencies (tasks of one step have no order). Run it all with: openjd run JOB --step Flakes --run-dependencies",
                job.chunks,
                job.wedge
                    .as_ref()
                    .map(|w| format!(", wedged over {} = {}", w.setting.name(), w.values.join(", ")))
                    .unwrap_or_default()
            ))
        ),
    );
    push(&mut t, "parameterDefinitions:");
    let param = |t: &mut String, lines: &[String]| {
        for (i, l) in lines.iter().enumerate() {
            t.push_str(if i == 0 { "  - " } else { "    " });
            t.push_str(l);
            t.push('\n');
        }
    };
    param(
        &mut t,
        &[
            "name: Fireflakes".into(),
            "type: STRING".into(),
            format!(
                "description: {}",
                y("the fireflakes executable on the workers (a name on PATH or an absolute path)")
            ),
            format!("default: {}", y("fireflakes")),
        ],
    );
    param(
        &mut t,
        &[
            "name: InputPattern".into(),
            "type: PATH".into(),
            "objectType: FILE".into(),
            "dataFlow: IN".into(),
            format!(
                "description: {}",
                y(&format!(
                    "the fire VDB sequence, frame tokens $F4, ####, %04d (this run: {})",
                    r.input
                ))
            ),
        ],
    );
    let wedged = job.wedge.is_some();
    if wedged {
        let (dir, name) = split_output(&r.output);
        param(
            &mut t,
            &[
                "name: OutputDir".into(),
                "type: PATH".into(),
                "objectType: DIRECTORY".into(),
                "dataFlow: OUT".into(),
                format!(
                    "description: {}",
                    y(&format!(
                        "folder of the wedge folders (each wedge writes OutputDir/<setting>-<value>/OutputName; this run: {dir})"
                    ))
                ),
            ],
        );
        param(
            &mut t,
            &[
                "name: OutputName".into(),
                "type: STRING".into(),
                format!(
                    "description: {}",
                    y("cache file pattern inside each wedge folder; the extension picks the format")
                ),
                format!("default: {}", y(&name)),
            ],
        );
    } else {
        param(
            &mut t,
            &[
                "name: OutputPattern".into(),
                "type: PATH".into(),
                "objectType: FILE".into(),
                "dataFlow: OUT".into(),
                format!(
                    "description: {}",
                    y(&format!(
                        "the cache pattern, e.g. /shots/x/flakes/fl.$F4.bgeo (this run: {})",
                        r.output
                    ))
                ),
            ],
        );
    }
    param(
        &mut t,
        &[
            "name: CheckpointDir".into(),
            "type: PATH".into(),
            "objectType: DIRECTORY".into(),
            "dataFlow: INOUT".into(),
            format!(
                "description: {}",
                y(&format!(
                    "folder for the chunk-to-chunk checkpoint{}; every worker must see it (this run: {})",
                    if wedged { " (one subfolder per wedge)" } else { "" },
                    r.checkpoint
                ))
            ),
        ],
    );
    param(
        &mut t,
        &[
            "name: Frames".into(),
            "type: STRING".into(),
            format!(
                "description: {}",
                y(&format!(
                    "frames: A-B, A-BxS, A,B,C-D (at least {} frames: the job has {} chunks)",
                    job.chunks, job.chunks
                ))
            ),
            format!("default: {}", y(&r.frames_text)),
        ],
    );
    let wedge_setting = job.wedge.as_ref().map(|w| w.setting);
    match &r.births {
        Births::Amount(a) if wedge_setting != Some(WedgeSetting::Amount) => param(
            &mut t,
            &[
                "name: Amount".into(),
                "type: FLOAT".into(),
                format!(
                    "description: {}",
                    y("the neural amount TH in [0, 1] (--amount)")
                ),
                format!("default: {a}"),
                "minValue: 0".into(),
                "maxValue: 1".into(),
            ],
        ),
        Births::TargetCount(n) => param(
            &mut t,
            &[
                "name: TargetCount".into(),
                "type: INT".into(),
                format!(
                    "description: {}",
                    y("births over the whole frame list (--target-count): the Calibrate step finds the --amount once, every chunk reads it")
                ),
                format!("default: {n}"),
                "minValue: 0".into(),
            ],
        ),
        Births::Keyed(k) if wedge_setting != Some(WedgeSetting::Amount) => param(
            &mut t,
            &[
                "name: Amount".into(),
                "type: STRING".into(),
                format!(
                    "description: {}",
                    y("the keyframed neural amount F:V,… (--amount; linear between keys, held outside)")
                ),
                format!("default: {}", y(k)),
            ],
        ),
        Births::Amount(_) | Births::Keyed(_) => {}
    }
    if wedge_setting != Some(WedgeSetting::Seed) {
        param(
            &mut t,
            &[
                "name: Seed".into(),
                "type: INT".into(),
                format!("description: {}", y("seed of every random decision")),
                format!("default: {}", r.seed),
                "minValue: 0".into(),
            ],
        );
    }
    push(&mut t, "steps:");
    let chains: Vec<Option<&str>> = match &job.wedge {
        None => vec![None],
        Some(w) => w.values.iter().map(|v| Some(v.as_str())).collect(),
    };
    let mut last_steps = Vec::new();
    let calibrated = matches!(r.births, Births::TargetCount(_));
    for value in &chains {
        let label = value.map(|v| job.wedge.as_ref().expect("wedged").label(v));
        let mut prev: Option<String> = None;
        if calibrated {
            let (name, checkpoint) = match &label {
                None => (
                    "Calibrate".to_string(),
                    "{{Param.CheckpointDir}}".to_string(),
                ),
                Some(l) => (
                    format!("Calibrate {l}"),
                    format!("{{{{Param.CheckpointDir}}}}/{l}"),
                ),
            };
            let seed = match (wedge_setting, value) {
                (Some(WedgeSetting::Seed), Some(v)) => v.to_string(),
                _ => "{{Param.Seed}}".into(),
            };
            let args = job.calibrate_args(
                "{{Param.InputPattern}}",
                "{{Param.Frames}}",
                "{{Param.TargetCount}}",
                &seed,
                &checkpoint,
            );
            push(&mut t, &format!("  - name: {}", y(&name)));
            push(
                &mut t,
                &format!(
                    "    description: {}",
                    y(&format!("the --amount giving TargetCount births over the Frames list, written to {checkpoint}/{CALIBRATION_FILE} for every chunk"))
                ),
            );
            push(&mut t, &run_script(&args));
            prev = Some(name);
        }
        for k in 1..=job.chunks {
            let name = match (&label, k == job.chunks) {
                (None, true) => "Flakes".to_string(),
                (None, false) => format!("Flakes {}", job.chunk_label(k)),
                (Some(l), _) => format!("Flakes {l} {}", job.chunk_label(k)),
            };
            let (output, checkpoint) = match &label {
                None => (
                    "{{Param.OutputPattern}}".to_string(),
                    "{{Param.CheckpointDir}}".to_string(),
                ),
                Some(l) => (
                    format!("{{{{Param.OutputDir}}}}/{l}/{{{{Param.OutputName}}}}"),
                    format!("{{{{Param.CheckpointDir}}}}/{l}"),
                ),
            };
            let mut args: Vec<String> = [
                "--progress",
                "plain",
                "run",
                "--input",
                "{{Param.InputPattern}}",
                "--output",
                &output,
                "--checkpoint",
                &checkpoint,
                "--frames",
                "{{Param.Frames}}",
                "--chunk",
                &format!("{k}/{}", job.chunks),
            ]
            .iter()
            .map(|s| s.to_string())
            .collect();
            if k > 1 {
                args.push("--resume".into());
            }
            match (&r.births, wedge_setting, value) {
                (_, Some(WedgeSetting::Amount), Some(v)) => {
                    args.extend(["--amount".into(), v.to_string()])
                }
                (Births::Amount(_) | Births::Keyed(_), _, _) => {
                    args.extend(["--amount".into(), "{{Param.Amount}}".into()])
                }
                (Births::TargetCount(_), _, _) => args.extend([
                    "--amount-from".into(),
                    format!("{checkpoint}/{CALIBRATION_FILE}"),
                ]),
            }
            match (wedge_setting, value) {
                (Some(WedgeSetting::Seed), Some(v)) => {
                    args.extend(["--seed".into(), v.to_string()])
                }
                _ => args.extend(["--seed".into(), "{{Param.Seed}}".into()]),
            }
            args.extend(r.rest.iter().cloned());
            push(&mut t, &format!("  - name: {}", y(&name)));
            push(
                &mut t,
                &format!(
                    "    description: {}",
                    y(&format!(
                        "frames of {} of the Frames list{}",
                        job.chunk_label(k),
                        if k > 1 {
                            "; resumes from the checkpoint the previous chunk wrote"
                        } else {
                            ""
                        }
                    ))
                ),
            );
            if let Some(p) = &prev {
                push(&mut t, "    dependencies:");
                push(&mut t, &format!("      - dependsOn: {}", y(p)));
            }
            push(&mut t, &run_script(&args));
            prev = Some(name);
        }
        last_steps.push(prev.expect("at least one chunk"));
    }
    if let Some(w) = &job.wedge {
        // the job ends when every chain has: a final step reads every wedge's caches back
        push(&mut t, "  - name: \"Flakes\"");
        push(
            &mut t,
            &format!(
                "    description: {}",
                y("every wedge finished: read each wedge's caches back (fireflakes compare of the sequence with itself fails on a missing or unreadable frame)")
            ),
        );
        push(&mut t, "    parameterSpace:");
        push(&mut t, "      taskParameterDefinitions:");
        push(&mut t, "        - name: Wedge");
        push(&mut t, "          type: STRING");
        push(
            &mut t,
            &format!(
                "          range: [{}]",
                w.values
                    .iter()
                    .map(|v| y(&w.label(v)))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        );
        push(&mut t, "    dependencies:");
        for s in &last_steps {
            push(&mut t, &format!("      - dependsOn: {}", y(s)));
        }
        let pat = "{{Param.OutputDir}}/{{Task.Param.Wedge}}/{{Param.OutputName}}";
        push(
            &mut t,
            &run_script(&[
                "--progress",
                "plain",
                "compare",
                pat,
                pat,
                "--frames",
                "{{Param.Frames}}",
            ]),
        );
    }
    Ok(t)
}

/// `dir/name` of an output pattern (`.` when it has no folder).
fn split_output(output: &str) -> (String, String) {
    let p = std::path::Path::new(output);
    let name = p
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| output.to_string());
    let dir = p
        .parent()
        .map(|d| d.to_string_lossy().into_owned())
        .filter(|d| !d.is_empty())
        .unwrap_or_else(|| ".".into());
    (dir, name)
}

/// A word for a POSIX shell: single-quoted unless it is plainly safe.
pub fn shell_quote(s: &str) -> String {
    if !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"-_./=:,+@%".contains(&b))
    {
        return s.to_string();
    }
    format!("'{}'", s.replace('\'', "'\"'\"'"))
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// An OpenCue layer or job name: word characters and dots (Cuebot lowercases and maps `-` to
/// `_`; we write it that way).
fn cue_name(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' || c == '_' {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .collect()
}

/// The OpenCue job spec (cjsl 1.15, the version pyoutline writes) of `job`: one layer per
/// chunk (its frames as `<range>`, one task), each `LAYER_ON_LAYER` on the one before; the last
/// layer of a chain is `flakes` (wedges: `flakes_<setting>_<value>`), and wedge chains are
/// independent (they run in parallel).
pub fn opencue_spec(job: &FarmJob, cue: &CueOptions) -> Result<String> {
    job.validate()?;
    refuse(&job.all_args(), |a| {
        if a.contains('!') {
            return Some("contains '!', which csh login shells expand even inside quotes".into());
        }
        let b = a.as_bytes();
        for i in 0..b.len() {
            if b[i] == b'#' {
                if let Some(j) = b[i + 1..].iter().position(|&c| c == b'#') {
                    let inner = &b[i + 1..i + 1 + j];
                    if !inner.is_empty()
                        && inner.iter().all(|c| c.is_ascii_uppercase() || *c == b'_')
                    {
                        return Some(format!(
                            "contains #{}#, which OpenCue replaces per frame",
                            String::from_utf8_lossy(inner)
                        ));
                    }
                }
            }
        }
        None
    })?;
    if cue.user == "root" || cue.uid == 0 {
        return Err(Error::param(
            "user",
            "OpenCue refuses jobs launched as root (user root or uid 0): give the artist's --user and --uid",
        ));
    }
    for (field, v) in [
        ("show", &cue.show),
        ("shot", &cue.shot),
        ("name", &job.name),
    ] {
        let n = cue_name(v);
        if n.len() < 3 {
            return Err(Error::param(
                field,
                format!("{v:?}: OpenCue needs at least 3 word characters"),
            ));
        }
    }
    let r = &job.run;
    let job_name = cue_name(&job.name);
    let mut layers = String::new();
    let mut depends = String::new();
    let chains: Vec<Option<&str>> = match &job.wedge {
        None => vec![None],
        Some(w) => w.values.iter().map(|v| Some(v.as_str())).collect(),
    };
    let frames_text = frame_ranges(&r.frames);
    for value in &chains {
        let label = value.map(|v| {
            let w = job.wedge.as_ref().expect("wedged");
            (
                w.label(v),
                cue_name(&format!("{}_{}", w.setting.name(), v.replace('.', "p"))),
            )
        });
        let (output, checkpoint) = match &label {
            None => (r.output.clone(), r.checkpoint.clone()),
            Some((l, _)) => {
                let (dir, name) = split_output(&r.output);
                (
                    format!("{dir}/{l}/{name}"),
                    format!("{}/{l}", r.checkpoint.trim_end_matches('/')),
                )
            }
        };
        let mut prev: Option<String> = None;
        if let Births::TargetCount(n) = r.births {
            let name = match &label {
                None => "calibrate".to_string(),
                Some((_, l)) => format!("calibrate_{l}"),
            };
            let seed = match (job.wedge.as_ref().map(|w| w.setting), value) {
                (Some(WedgeSetting::Seed), Some(v)) => v.to_string(),
                _ => r.seed.to_string(),
            };
            let mut args = vec![cue.executable.clone()];
            args.extend(job.calibrate_args(
                &r.input,
                &frames_text,
                &n.to_string(),
                &seed,
                checkpoint.trim_end_matches('/'),
            ));
            let cmd: Vec<String> = args.iter().map(|a| shell_quote(a)).collect();
            layers.push_str(&format!(
                "<layer name=\"{name}\" type=\"Render\"><cmd>{}</cmd><range>{}</range><chunk>{}</chunk><env/><services><service>shell</service></services><outputs/></layer>",
                xml_escape(&cmd.join(" ")),
                frames_text,
                r.frames.len()
            ));
            prev = Some(name);
        }
        for k in 1..=job.chunks {
            let name = match (&label, k == job.chunks) {
                (None, true) => "flakes".to_string(),
                (None, false) => format!("flakes_c{k:03}"),
                (Some((_, l)), true) => format!("flakes_{l}"),
                (Some((_, l)), false) => format!("flakes_{l}_c{k:03}"),
            };
            let part = &r.frames[crate::session::Chunk {
                index: k,
                count: job.chunks,
            }
            .range(r.frames.len())];
            let mut args: Vec<String> = vec![
                cue.executable.clone(),
                "--progress".into(),
                "plain".into(),
                "run".into(),
                "--input".into(),
                r.input.clone(),
                "--output".into(),
                output.clone(),
                "--checkpoint".into(),
                checkpoint.clone(),
                "--frames".into(),
                frames_text.clone(),
                "--chunk".into(),
                format!("{k}/{}", job.chunks),
            ];
            if k > 1 {
                args.push("--resume".into());
            }
            match (&r.births, job.wedge.as_ref().map(|w| w.setting), value) {
                (_, Some(WedgeSetting::Amount), Some(v)) => {
                    args.extend(["--amount".into(), v.to_string()])
                }
                (Births::Amount(a), _, _) => args.extend(["--amount".into(), a.to_string()]),
                (Births::Keyed(k), _, _) => args.extend(["--amount".into(), k.clone()]),
                (Births::TargetCount(_), _, _) => args.extend([
                    "--amount-from".into(),
                    format!("{}/{CALIBRATION_FILE}", checkpoint.trim_end_matches('/')),
                ]),
            }
            match (job.wedge.as_ref().map(|w| w.setting), value) {
                (Some(WedgeSetting::Seed), Some(v)) => {
                    args.extend(["--seed".into(), v.to_string()])
                }
                _ => args.extend(["--seed".into(), r.seed.to_string()]),
            }
            args.extend(r.rest.iter().cloned());
            let cmd: Vec<String> = args.iter().map(|a| shell_quote(a)).collect();
            layers.push_str(&format!(
                "<layer name=\"{name}\" type=\"Render\"><cmd>{}</cmd><range>{}</range><chunk>{}</chunk><env/><services><service>shell</service></services><outputs/></layer>",
                xml_escape(&cmd.join(" ")),
                frame_ranges(part),
                part.len()
            ));
            if let Some(p) = &prev {
                depends.push_str(&format!(
                    "<depend type=\"LAYER_ON_LAYER\" anyframe=\"False\"><depjob>{job_name}</depjob><deplayer>{name}</deplayer><onjob>{job_name}</onjob><onlayer>{p}</onlayer></depend>"
                ));
            }
            prev = Some(name);
        }
    }
    Ok(format!(
        "<?xml version=\"1.0\"?><!DOCTYPE spec PUBLIC \"SPI Cue  Specification Language\" \"http://localhost:8080/spcue/dtd/cjsl-1.15.dtd\"><spec><facility>{}</facility><show>{}</show><shot>{}</shot><user>{}</user><email>{}@example.com</email><uid>{}</uid><job name=\"{job_name}\"><paused>False</paused><priority>1</priority><maxretries>2</maxretries><autoeat>False</autoeat><env/><layers>{layers}</layers></job><depends>{depends}</depends></spec>\n",
        xml_escape(&cue.facility),
        xml_escape(&cue_name(&cue.show)),
        xml_escape(&cue_name(&cue.shot)),
        xml_escape(&cue.user),
        xml_escape(&cue.user),
        cue.uid
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(chunks: u32) -> FarmJob {
        FarmJob {
            name: "fireflakes flakes".into(),
            run: FarmRun {
                input: "/shots/a/fire.$F4.vdb".into(),
                output: "/shots/a/fl/fl.$F4.bgeo".into(),
                checkpoint: "/shots/a/ck".into(),
                frames_text: "1-16".into(),
                frames: (1..=16).collect(),
                births: Births::Amount(0.25),
                seed: 3,
                rest: vec!["--c-drag".into(), "0.5".into()],
                calibrate_rest: Vec::new(),
            },
            chunks,
            wedge: None,
        }
    }

    #[test]
    fn openjd_chains_one_step_per_chunk_ending_in_flakes() {
        let t = openjd_template(&job(3)).unwrap();
        let names: Vec<&str> = t
            .lines()
            .skip_while(|l| *l != "steps:")
            .filter_map(|l| l.strip_prefix("  - name: "))
            .collect();
        assert_eq!(
            names,
            ["\"Flakes chunk 1/3\"", "\"Flakes chunk 2/3\"", "\"Flakes\""]
        );
        assert!(t.contains("      - dependsOn: \"Flakes chunk 2/3\""));
        assert_eq!(
            t.matches("\"--resume\"").count(),
            2,
            "chunks 2 and 3 resume"
        );
        assert!(t.contains("\"--chunk\", \"3/3\", \"--resume\""));
        assert!(t.contains("\"--c-drag\", \"0.5\""));
        // PATH parameters carry no default
        for p in ["InputPattern", "OutputPattern", "CheckpointDir"] {
            let block: String = t
                .split("  - name: ")
                .find(|b| b.starts_with(p))
                .unwrap()
                .into();
            assert!(!block.contains("default:"), "{p}: {block}");
        }
        assert!(!t.contains("embeddedFiles"));
    }

    #[test]
    fn a_target_count_job_calibrates_once_then_every_chunk_reads_the_amount() {
        let mut j = job(2);
        j.run.births = Births::TargetCount(2000);
        j.run.calibrate_rest = vec!["--velocity-unit".into(), "voxels-per-time-unit".into()];
        let t = openjd_template(&j).unwrap();
        let names: Vec<&str> = t
            .lines()
            .skip_while(|l| *l != "steps:")
            .filter_map(|l| l.strip_prefix("  - name: "))
            .collect();
        assert_eq!(
            names,
            ["\"Calibrate\"", "\"Flakes chunk 1/2\"", "\"Flakes\""]
        );
        let cal = t
            .split("  - name: ")
            .find(|b| b.starts_with("\"Calibrate\""))
            .unwrap();
        assert!(
            cal.contains("\"calibrate\", \"--input\", \"{{Param.InputPattern}}\", \"--frames\", \"{{Param.Frames}}\", \"--target-count\", \"{{Param.TargetCount}}\", \"--seed\", \"{{Param.Seed}}\", \"--output\", \"{{Param.CheckpointDir}}/calibration.json\", \"--velocity-unit\", \"voxels-per-time-unit\"]"),
            "{cal}"
        );
        assert!(!cal.contains("--c-drag"), "calibrate takes no drag: {cal}");
        assert!(t.contains("      - dependsOn: \"Calibrate\""));
        assert_eq!(
            t.matches("\"--amount-from\", \"{{Param.CheckpointDir}}/calibration.json\"")
                .count(),
            2
        );
        assert!(!t.contains("\"run\", \"--target-count\""));
        // seed wedges calibrate per chain
        j.wedge = Some(Wedge::parse("seed=1,2").unwrap());
        let t = openjd_template(&j).unwrap();
        assert!(t.contains("name: \"Calibrate seed-2\""), "{t}");
        assert!(t.contains(
            "\"--seed\", \"2\", \"--output\", \"{{Param.CheckpointDir}}/seed-2/calibration.json\""
        ));
        // OpenCue: a calibrate layer first, the chunks after it
        let cue = CueOptions {
            executable: "fireflakes".into(),
            facility: "local".into(),
            show: "testing".into(),
            shot: "shot010".into(),
            user: "artist".into(),
            uid: 1000,
        };
        j.wedge = None;
        let x = opencue_spec(&j, &cue).unwrap();
        assert!(x.contains("<layers><layer name=\"calibrate\""), "{x}");
        assert!(x.contains("calibrate --input '/shots/a/fire.$F4.vdb' --frames 1-16 --target-count 2000 --seed 3 --output /shots/a/ck/calibration.json"), "{x}");
        assert!(x.contains("<deplayer>flakes_c001</deplayer><onjob>fireflakes_flakes</onjob><onlayer>calibrate</onlayer>"));
        assert_eq!(
            x.matches("--amount-from /shots/a/ck/calibration.json")
                .count(),
            2
        );
    }

    #[test]
    fn refusals_name_the_argument() {
        let mut j = job(3);
        j.run.rest.push("a{{b".into());
        let e = openjd_template(&j).unwrap_err().to_string();
        assert!(e.contains("a{{b") && e.contains("format string"), "{e}");
        assert!(openjd_template(&job(17))
            .unwrap_err()
            .to_string()
            .contains("17 chunks"));
        let mut j = job(1);
        j.run.frames = (1..=1000).collect();
        j.chunks = 501;
        assert!(openjd_template(&j)
            .unwrap_err()
            .to_string()
            .contains("at most 500"));
        let cue = CueOptions {
            executable: "fireflakes".into(),
            facility: "local".into(),
            show: "testing".into(),
            shot: "shot010".into(),
            user: "artist".into(),
            uid: 1000,
        };
        let mut j = job(2);
        j.run.output = "/x/#JOB#/fl.$F4.bgeo".into();
        assert!(opencue_spec(&j, &cue)
            .unwrap_err()
            .to_string()
            .contains("#JOB#"));
        let root = CueOptions {
            uid: 0,
            ..cue.clone()
        };
        assert!(opencue_spec(&job(2), &root)
            .unwrap_err()
            .to_string()
            .contains("root"));
        assert!(Wedge::parse("amount=0.1").is_err());
        assert!(Wedge::parse("amount=0.1,2").is_err());
        assert!(Wedge::parse("substeps=1,2").is_err());
        assert!(Wedge::parse("seed=1,1").is_err());
    }

    #[test]
    fn opencue_layers_keep_chunks_in_order_and_quote_every_word() {
        let cue = CueOptions {
            executable: "fireflakes".into(),
            facility: "local".into(),
            show: "testing".into(),
            shot: "shot010".into(),
            user: "artist".into(),
            uid: 1000,
        };
        let mut j = job(3);
        j.run.rest.push("it's".into());
        let x = opencue_spec(&j, &cue).unwrap();
        assert!(x.contains("<layer name=\"flakes_c001\""));
        assert!(x.contains("<range>1-6</range><chunk>6</chunk>"));
        assert!(x.contains("<layer name=\"flakes\" type=\"Render\">"));
        assert!(x.contains("<range>12-16</range><chunk>5</chunk>"));
        assert!(x.contains("'/shots/a/fire.$F4.vdb'"));
        assert!(
            x.contains("'it'\"'\"'s'") || x.contains("'it'&quot;'&quot;'s'"),
            "{x}"
        );
        assert!(x.contains("<deplayer>flakes</deplayer><onjob>fireflakes_flakes</onjob><onlayer>flakes_c002</onlayer>"));
        let mut w = job(2);
        w.wedge = Some(Wedge::parse("seed=1,2").unwrap());
        let x = opencue_spec(&w, &cue).unwrap();
        assert!(x.contains("flakes_seed_1_c001") && x.contains("<layer name=\"flakes_seed_2\""));
        assert!(x.contains("/shots/a/fl/seed-2/fl.$F4.bgeo"));
        assert_eq!(x.matches("<depend ").count(), 2, "two chains of two");
    }

    #[test]
    fn shell_quoting() {
        assert_eq!(shell_quote("plain-1.5"), "plain-1.5");
        assert_eq!(shell_quote("a b"), "'a b'");
        assert_eq!(shell_quote("$F4"), "'$F4'");
        assert_eq!(shell_quote("it's"), "'it'\"'\"'s'");
        assert_eq!(shell_quote(""), "''");
    }
}
