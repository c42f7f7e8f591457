//! Instructions generated from the expert's path: the path is cut into sub-goals at room
//! changes, each described with one of many templates and synonyms. Two generators:
//! R2R style (short, 15-45 words) and RxR style (longer, finer-grained, its own phrasing and
//! vocabulary; used only for the generalisation split). Every sub-instruction records its
//! token span and the range of expert actions that carries it out (the ground-truth alignment,
//! for evaluation only).

use crate::action::{wrap_angle, Pose};
use crate::house::{Object, RoomKind};
use crate::world::World;
use rand::seq::IndexedRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Which generator wrote an instruction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Style {
    R2r,
    Rxr,
}

/// One sub-instruction: tokens `tokens.0..tokens.1` of the instruction, carried out by the
/// expert's actions `steps.0..steps.1`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SubInstruction {
    pub tokens: (usize, usize),
    pub steps: (usize, usize),
}

/// The ground truth at simulator step `step` of an expert path: the sub-instruction being
/// carried out (the last one past the end) and k_true, the tokens done, interpolated linearly
/// within it. `None` without sub-instructions.
pub fn true_progress(subs: &[SubInstruction], step: usize) -> Option<(&SubInstruction, f64)> {
    let sub = subs
        .iter()
        .find(|x| step >= x.steps.0 && step < x.steps.1)
        .or(subs.last())?;
    let span = (sub.steps.1 - sub.steps.0).max(1) as f64;
    let within = ((step.saturating_sub(sub.steps.0)) as f64 / span).min(1.0);
    Some((
        sub,
        sub.tokens.0 as f64 + within * (sub.tokens.1 - sub.tokens.0) as f64,
    ))
}

/// A generated instruction with its ground-truth alignment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Instruction {
    pub text: String,
    /// Lower-case words and punctuation, in order; `text` split by [`tokenize`].
    pub tokens: Vec<String>,
    pub sub_instructions: Vec<SubInstruction>,
}

/// Lower-case word tokens with `.`, `,` and `;` as tokens of their own.
pub fn tokenize(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for raw in text.split_whitespace() {
        let mut word = raw.to_lowercase();
        let mut trailing = Vec::new();
        while let Some(c) = word
            .chars()
            .last()
            .filter(|c| matches!(c, '.' | ',' | ';' | '!' | '?'))
        {
            trailing.push(c.to_string());
            word.pop();
        }
        if !word.is_empty() {
            out.push(word);
        }
        out.extend(trailing.into_iter().rev());
    }
    out
}

/// Number of words (tokens that are not punctuation).
pub fn word_count(tokens: &[String]) -> usize {
    tokens
        .iter()
        .filter(|t| t.chars().any(|c| c.is_alphanumeric()))
        .count()
}

/// What the path does, as the generators see it.
struct Route<'a> {
    /// Rooms in visiting order, with the first state index inside each.
    rooms: Vec<(usize, usize)>,
    /// Turn at each doorway: +1 left, -1 right, 0 straight (len = rooms - 1).
    door_turns: Vec<i8>,
    /// Initial turn: 2 around, 1 left, -1 right, 0 none.
    initial_turn: i8,
    /// Per room on the route, the closest landmark passed and its side (+1 left, -1 right).
    passed: Vec<Option<(&'a Object, i8)>>,
    /// Kind of each room on the route.
    kinds: Vec<RoomKind>,
    goal: &'a Object,
    n_actions: usize,
}

/// Generates the instruction for an expert path, or `None` when the path does not make a good
/// episode (it revisits a room, has too few or too many sub-goals, or no wording fits the
/// length bounds).
pub fn generate(
    world: &World,
    start: Pose,
    poses: &[Pose],
    goal_object: usize,
    style: Style,
    rng: &mut ChaCha8Rng,
) -> Option<Instruction> {
    let route = analyse(world, start, poses, goal_object)?;
    let (min_words, max_words) = match style {
        Style::R2r => (15, 45),
        Style::Rxr => (40, 140),
    };
    for attempt in 0..24 {
        let verbose = attempt >= 8;
        let sentences = match style {
            Style::R2r => r2r(&route, rng, verbose),
            Style::Rxr => rxr(&route, rng),
        };
        let instr = assemble(&route, &sentences);
        let n = word_count(&instr.tokens);
        if (min_words..=max_words).contains(&n) {
            return Some(instr);
        }
    }
    None
}

fn analyse<'a>(
    world: &'a World,
    start: Pose,
    poses: &[Pose],
    goal_object: usize,
) -> Option<Route<'a>> {
    let house = &world.house;
    let states: Vec<Pose> = std::iter::once(start)
        .chain(poses.iter().copied())
        .collect();
    let mut room = world.room_at(start.x, start.y)?;
    let mut rooms = vec![(room, 0usize)];
    for (s, p) in states.iter().enumerate().skip(1) {
        if let Some(r) = world.room_at(p.x, p.y) {
            if r != room {
                if rooms.iter().any(|(seen, _)| *seen == r) {
                    return None;
                }
                rooms.push((r, s));
                room = r;
            }
        }
    }
    let goal = house.objects.get(goal_object)?;
    if rooms.len() < 2 || rooms.len() > 6 || rooms.last()?.0 != goal.room {
        return None;
    }
    let heading_between = |a: usize, b: usize| {
        let (p, q) = (
            states[a.min(states.len() - 1)],
            states[b.min(states.len() - 1)],
        );
        (q.y - p.y).atan2(q.x - p.x)
    };
    // The state about `m` metres of path after (or before) state `s`.
    let along = |s: usize, m: f32, forward: bool| {
        let mut acc = 0.0;
        let mut i = s;
        loop {
            let j = if forward {
                if i + 1 >= states.len() {
                    return i;
                }
                i + 1
            } else {
                if i == 0 {
                    return 0;
                }
                i - 1
            };
            acc += states[i].dist(&states[j]);
            i = j;
            if acc >= m {
                return i;
            }
        }
    };
    let door_turns = rooms[1..]
        .iter()
        .map(|&(_, s)| {
            let before = along(s, 1.2, false);
            let after = along(s, 1.5, true);
            let turn = wrap_angle(heading_between(s, after) - heading_between(before, s));
            classify_turn(turn)
        })
        .collect();
    let first = along(0, 1.0, true);
    let initial = if first == 0 {
        0.0
    } else {
        wrap_angle(heading_between(0, first) - start.heading)
    };
    let initial_turn = if initial.abs() > 135f32.to_radians() {
        2
    } else if initial > 45f32.to_radians() {
        1
    } else if initial < -45f32.to_radians() {
        -1
    } else {
        0
    };
    let mut passed = Vec::new();
    for (k, &(r, s0)) in rooms.iter().enumerate() {
        let s1 = rooms.get(k + 1).map(|x| x.1).unwrap_or(states.len());
        let mut best: Option<(f32, &Object, i8)> = None;
        for (oi, o) in house.objects.iter().enumerate() {
            if oi == goal_object || o.room != r {
                continue;
            }
            for p in &states[s0..s1] {
                let d = o.distance_to(p.x, p.y);
                if d < 1.2 && best.is_none_or(|b| d < b.0) {
                    let (cx, cy) = o.centre();
                    let (hx, hy) = p.dir();
                    let cross = hx * (cy - p.y) - hy * (cx - p.x);
                    best = Some((d, o, if cross >= 0.0 { 1 } else { -1 }));
                }
            }
        }
        passed.push(best.map(|(_, o, side)| (o, side)));
    }
    let kinds = rooms.iter().map(|&(r, _)| house.rooms[r].kind).collect();
    Some(Route {
        kinds,
        rooms,
        door_turns,
        initial_turn,
        passed,
        goal,
        n_actions: poses.len(),
    })
}

fn classify_turn(a: f32) -> i8 {
    if a > 35f32.to_radians() {
        1
    } else if a < -35f32.to_radians() {
        -1
    } else {
        0
    }
}

fn assemble(route: &Route, sentences: &[String]) -> Instruction {
    let mut tokens = Vec::new();
    let mut sub = Vec::new();
    for (k, s) in sentences.iter().enumerate() {
        let t0 = tokens.len();
        tokens.extend(tokenize(s));
        let step0 = if k == 0 { 0 } else { route.rooms[k].1 };
        let step1 = route
            .rooms
            .get(k + 1)
            .map(|r| r.1)
            .unwrap_or(route.n_actions);
        sub.push(SubInstruction {
            tokens: (t0, tokens.len()),
            steps: (step0, step1),
        });
    }
    Instruction {
        text: sentences.join(" "),
        tokens,
        sub_instructions: sub,
    }
}

fn pick<'a>(rng: &mut ChaCha8Rng, options: &[&'a str]) -> &'a str {
    options.choose(rng).copied().unwrap_or("")
}

fn room_name(kind: RoomKind, rng: &mut ChaCha8Rng) -> &'static str {
    pick(rng, kind.synonyms())
}

fn object_name(o: &Object, rng: &mut ChaCha8Rng) -> String {
    format!("{} {}", o.colour.name(), pick(rng, o.category.synonyms()))
}

fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().collect::<String>() + c.as_str(),
        None => String::new(),
    }
}

fn side_word(side: i8) -> &'static str {
    if side > 0 {
        "left"
    } else {
        "right"
    }
}

fn fill(template: &str, here: &str, next: &str, obj: &str) -> String {
    template
        .replace("{here}", here)
        .replace("{next}", next)
        .replace("{obj}", obj)
}

/// R2R style: one short sentence per sub-goal.
fn r2r(route: &Route, rng: &mut ChaCha8Rng, verbose: bool) -> Vec<String> {
    let n = route.rooms.len();
    let mut out = Vec::new();
    for i in 0..n - 1 {
        let here = room_name(route.kinds[i], rng);
        let next = room_name(route.kinds[i + 1], rng);
        let obj = route.passed[i].map(|(o, _)| object_name(o, rng));
        let mut s = String::new();
        if i == 0 {
            let lead = match route.initial_turn {
                2 => pick(
                    rng,
                    &[
                        "turn around and ",
                        "turn around, then ",
                        "face the other way and ",
                    ],
                ),
                1 => pick(
                    rng,
                    &["turn left and ", "turn to your left and ", "go left and "],
                ),
                -1 => pick(
                    rng,
                    &[
                        "turn right and ",
                        "turn to your right and ",
                        "go right and ",
                    ],
                ),
                _ if verbose => pick(
                    rng,
                    &[
                        "go straight and ",
                        "walk forward and ",
                        "head straight and ",
                    ],
                ),
                _ => "",
            };
            s.push_str(lead);
            if let Some(obj) = &obj {
                if verbose || rng.random_bool(0.5) {
                    s.push_str(&fill(
                        pick(rng, &["walk past the {obj} and ", "go by the {obj} and "]),
                        "",
                        "",
                        obj,
                    ));
                }
            }
            let exit = pick(
                rng,
                &[
                    "walk out of the {here}",
                    "exit the {here}",
                    "leave the {here}",
                    "head out of the {here}",
                    "go out of the {here}",
                ],
            );
            let into = pick(
                rng,
                &[
                    " into the {next}",
                    " and enter the {next}",
                    " to the {next}",
                    " and go into the {next}",
                ],
            );
            s.push_str(&fill(exit, here, next, ""));
            s.push_str(&fill(into, here, next, ""));
        } else {
            let t = match &obj {
                Some(_) if verbose => pick(
                    rng,
                    &[
                        "walk through the {here}, past the {obj}, into the {next}",
                        "cross the {here} and go past the {obj} into the {next}",
                    ],
                ),
                Some(_) => pick(
                    rng,
                    &[
                        "go past the {obj} into the {next}",
                        "walk past the {obj} and enter the {next}",
                        "pass the {obj} and go into the {next}",
                        "continue past the {obj} into the {next}",
                    ],
                ),
                None => pick(
                    rng,
                    &[
                        "walk through the {here} into the {next}",
                        "continue through the {here} to the {next}",
                        "go across the {here} and enter the {next}",
                        "cross the {here} into the {next}",
                    ],
                ),
            };
            s.push_str(&fill(t, here, next, obj.as_deref().unwrap_or("")));
        }
        match route.door_turns[i] {
            1 => s.push_str(pick(
                rng,
                &[" and turn left", ", then turn left", " and go left"],
            )),
            -1 => s.push_str(pick(
                rng,
                &[" and turn right", ", then turn right", " and go right"],
            )),
            _ if verbose => s.push_str(pick(
                rng,
                &[" and keep going straight", " and continue straight ahead"],
            )),
            _ => {}
        }
        out.push(capitalise(&s) + ".");
    }
    let goal = object_name(route.goal, rng);
    let last_obj = route.passed[n - 1].map(|(o, _)| object_name(o, rng));
    let mut s = String::new();
    if let Some(o) = last_obj.filter(|_| verbose) {
        s.push_str(&fill(
            pick(rng, &["walk past the {obj} and ", "go by the {obj} and "]),
            "",
            "",
            &o,
        ));
    }
    let stop = if verbose {
        pick(
            rng,
            &[
                "walk up to the {obj} and stop next to it",
                "go to the {obj} and wait there",
                "stop right next to the {obj}",
            ],
        )
    } else {
        pick(
            rng,
            &[
                "stop next to the {obj}",
                "wait by the {obj}",
                "stop in front of the {obj}",
                "stand near the {obj}",
                "stop when you reach the {obj}",
                "walk to the {obj} and stop",
            ],
        )
    };
    s.push_str(&fill(stop, "", "", &goal));
    out.push(capitalise(&s) + ".");
    out
}

/// RxR style: longer, finer-grained, its own vocabulary ("doorway", "destination", "make a
/// left", sides of passed landmarks).
fn rxr(route: &Route, rng: &mut ChaCha8Rng) -> Vec<String> {
    let n = route.rooms.len();
    let mut out = Vec::new();
    for i in 0..n - 1 {
        let here = room_name(route.kinds[i], rng);
        let next = room_name(route.kinds[i + 1], rng);
        let mut s = Vec::new();
        if i == 0 {
            s.push(fill(
                pick(
                    rng,
                    &[
                        "You are starting in the {here}.",
                        "You begin inside a {here}.",
                        "Right now you're standing in the {here}.",
                    ],
                ),
                here,
                next,
                "",
            ));
            if let Some((o, side)) = route.passed[0] {
                s.push(format!(
                    "{} {} on your {} hand side.",
                    pick(rng, &["There is a", "You should notice a", "Look for a"]),
                    object_name(o, rng),
                    side_word(side)
                ));
            }
            s.push(
                match route.initial_turn {
                    2 => pick(
                        rng,
                        &[
                            "Turn all the way around until the doorway is ahead of you.",
                            "Spin around so that you face the opposite direction.",
                        ],
                    ),
                    1 => pick(
                        rng,
                        &[
                            "Turn to your left until you are facing the doorway.",
                            "Rotate left a bit so the exit is in front of you.",
                        ],
                    ),
                    -1 => pick(
                        rng,
                        &[
                            "Turn to your right until you are facing the doorway.",
                            "Rotate right a bit so the exit is in front of you.",
                        ],
                    ),
                    _ => pick(
                        rng,
                        &[
                            "The doorway should be roughly in front of you.",
                            "You are already facing the way out.",
                        ],
                    ),
                }
                .to_string(),
            );
            s.push(fill(
                pick(
                    rng,
                    &[
                        "Proceed through the doorway to leave the {here}, and you'll find yourself in the {next}.",
                        "Walk forward and go through the doorway; that takes you into the {next}.",
                        "Make your way out of the {here} and step into the {next}.",
                    ],
                ),
                here,
                next,
                "",
            ));
        } else {
            s.push(fill(
                pick(
                    rng,
                    &[
                        "Now you're in the {here}.",
                        "This is the {here}.",
                        "You have reached the {here}.",
                    ],
                ),
                here,
                next,
                "",
            ));
            match route.passed[i] {
                Some((o, side)) => s.push(format!(
                    "{} {} on your {} hand side.",
                    pick(
                        rng,
                        &[
                            "Keep moving forward, passing the",
                            "Carry on ahead and walk by the"
                        ]
                    ),
                    object_name(o, rng),
                    side_word(side)
                )),
                None => {
                    s.push(pick(rng, &["Keep walking ahead.", "Carry on across it."]).to_string())
                }
            }
            s.push(fill(
                pick(
                    rng,
                    &[
                        "Proceed into the {next} through the next doorway.",
                        "Head for the doorway that leads to the {next} and go through it.",
                    ],
                ),
                here,
                next,
                "",
            ));
        }
        s.push(
            match route.door_turns[i] {
                1 => pick(
                    rng,
                    &[
                        "Once you are through, make a left.",
                        "After the doorway, veer to the left.",
                    ],
                ),
                -1 => pick(
                    rng,
                    &[
                        "Once you are through, make a right.",
                        "After the doorway, veer to the right.",
                    ],
                ),
                _ => pick(
                    rng,
                    &[
                        "Keep heading straight after the doorway.",
                        "Then just continue forward.",
                    ],
                ),
            }
            .to_string(),
        );
        out.push(s.join(" "));
    }
    let goal = object_name(route.goal, rng);
    let mut s = vec![format!(
        "{} {}.",
        pick(
            rng,
            &[
                "Your destination is the",
                "You are looking for the",
                "The place to finish is beside the"
            ]
        ),
        goal
    )];
    if let Some((o, side)) = route.passed[n - 1] {
        s.push(format!(
            "You'll pass the {} on your {}.",
            object_name(o, rng),
            side_word(side)
        ));
    }
    s.push(
        pick(
            rng,
            &[
                "Walk up to it and stop right beside it.",
                "Go over and come to a halt next to it.",
            ],
        )
        .to_string(),
    );
    if rng.random_bool(0.5) {
        s.push(
            pick(
                rng,
                &["That's it, you're done.", "That is your destination."],
            )
            .to_string(),
        );
    }
    out.push(s.join(" "));
    out
}
