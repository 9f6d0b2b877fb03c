//! The flags the supervisor derives from a graph file for occ's own stage binaries.
//!
//! A node whose binary is its kind's default (`occ-<kind>`) gets, after the common stage
//! arguments, its settings as flags: the grid (`--profile`), the sweep size (`--max-points`),
//! one flag per edge named after the message type (`--sweep sweep`, `--bev-input bev_input`,
//! `--forecast forecast`, ...), and the kind's own section (`[node.ingest]`,
//! `[node.forecaster]`). In lock-step, ingest is told which nodes pace it (`--credit-from`:
//! every other node). In train mode every queue is `lead + 2` deep (`--queue-depth`) and
//! ingest may run `lead` sweeps ahead (`--credit-window lead + 1`; lead = the longest horizon
//! in sweeps), so the critic and the scorer hold a frame's future when its forecast comes.
//! The forecaster's `variant` goes to the forecaster (`--variant`), to the critic when the
//! head is read as freespace (`ff`: `--variant ff`), to the scorer whenever it is not `ours`
//! (FF plans on its negated freespace head, IL on its learned cost alone), and `il` leaves the
//! critic's gradient edge unwired (neither `--grad-occ` flag is passed). In lock-step the
//! critic evaluates every ray of a future sweep (`--max-rays 0`); in real time it keeps its
//! default cap, so that it keeps up with a dense sensor, and in `SCHED_IDLE` it gets one
//! thread a core (`--threads`).
//! The recorder gets the graph file (`--graph-file`), to store it in the
//! recording. The node's `args` come last, and a flag they already name is not generated,
//! so a graph file can override any derived setting. Other binaries (tools, test doubles)
//! get only the common arguments and their `args`.

use occ_graph::{Backend, CpuPriority, Graph, MessageType, Node, NodeKind, Pace, Variant};

/// The flag of a message type's service: `--bev-input` for `bev_input`.
pub fn service_flag(message: MessageType) -> String {
    format!("--{}", message.name().replace('_', "-"))
}

/// Whether `args` already sets `flag` (as `--flag value` or `--flag=value`).
fn names_flag(args: &[String], flag: &str) -> bool {
    args.iter().any(|a| {
        a == flag
            || a.strip_prefix(flag)
                .is_some_and(|rest| rest.starts_with('='))
    })
}

/// Lock-step credit timeout in train mode: 10 minutes (a training step on a CPU can take
/// seconds; passing the trainer over would overflow the queues).
pub const TRAIN_CREDIT_TIMEOUT_MS: u64 = 600_000;

/// How many sweeps ingest runs ahead of the trainer in train mode: the longest horizon.
pub fn train_lead_sweeps(graph: &Graph) -> usize {
    graph.grid().horizon_sweeps().last().copied().unwrap_or(0)
}

/// Most threads a real-time critic in `SCHED_IDLE` gets: one a core, at most 8.
const MAX_IDLE_CRITIC_THREADS: usize = 8;

/// The real-time idle critic's `--threads`: the cores this process may run on, at most
/// [`MAX_IDLE_CRITIC_THREADS`].
fn idle_critic_threads() -> usize {
    std::thread::available_parallelism()
        .map_or(1, std::num::NonZeroUsize::get)
        .clamp(1, MAX_IDLE_CRITIC_THREADS)
}

/// The derived flags of `node` in `graph`, without the node's own `args` (see the module
/// documentation). Empty for a binary that is not the kind's default.
pub fn stage_flags(graph: &Graph, node: &Node) -> Vec<String> {
    if node.binary != node.kind.default_binary() {
        return Vec::new();
    }
    let mut flags: Vec<(String, String)> = Vec::new();
    let consumes_sweeps = node
        .inputs
        .iter()
        .chain(&node.outputs)
        .any(|e| e.message == MessageType::Sweep);
    if node.kind != NodeKind::Ingest
        && let Some(profile) = graph.grid_profile()
    {
        flags.push(("--profile".into(), profile.name().into()));
        // the graph file's ego box, where it is not the profile's, to every stage that uses it
        let b = graph.grid().config().ego_box;
        let uses_ego_box = matches!(
            node.kind,
            NodeKind::Voxelizer
                | NodeKind::Forecaster
                | NodeKind::Critic
                | NodeKind::Scorer
                | NodeKind::Recorder
        );
        if uses_ego_box && b != profile.config().ego_box {
            flags.push((
                "--ego-box".into(),
                format!("{},{},{},{}", b.x_min_m, b.x_max_m, b.y_min_m, b.y_max_m),
            ));
        }
    }
    if consumes_sweeps {
        flags.push(("--max-points".into(), graph.max_points().to_string()));
    }
    let variant = graph.forecaster_variant();
    for edge in node.inputs.iter().chain(&node.outputs) {
        // IL trains on the planner's loss alone: the critic's gradient is not wired
        let unwired = edge.message == MessageType::GradOcc && variant == Variant::Il;
        if (!edge.message.is_feedback() || graph.mode() == occ_graph::Mode::Train) && !unwired {
            flags.push((service_flag(edge.message), edge.service.clone()));
        }
    }
    // the critic reads an FF head as freespace; the scorer also plans IL on its learned cost
    // alone
    let told = match node.kind {
        NodeKind::Critic => variant.head_is_freespace(),
        NodeKind::Scorer => variant != Variant::Ours,
        _ => false,
    };
    if told {
        flags.push(("--variant".into(), variant.name().into()));
    }
    if let Some(ingest) = &node.ingest {
        flags.push(("--source".into(), ingest.source.name().into()));
        if let Some(log) = &ingest.log {
            flags.push(("--log".into(), log.display().to_string()));
        }
        flags.push(("--pace".into(), ingest.pace.to_string()));
        if let Some(scenario) = &ingest.scenario {
            flags.push(("--scenario".into(), scenario.clone()));
        }
        flags.push(("--seed".into(), ingest.seed.to_string()));
        for (flag, value) in ingest.topics.flags() {
            flags.push((flag.into(), value.into()));
        }
        if let Some(h) = ingest.sensor_height_m {
            flags.push(("--sensor-height-m".into(), h.to_string()));
        }
        if let Some(service) = &ingest.pose_service {
            flags.push(("--pose-service".into(), service.clone()));
        }
        if let Some(ms) = ingest.pose_max_age_ms {
            flags.push(("--pose-max-age-ms".into(), ms.to_string()));
        }
        // a mode overlay may switch a UDP graph to a log: its UDP settings then rest
        if ingest.source == occ_graph::Source::Udp {
            if let Some(addr) = ingest.udp_bind {
                flags.push(("--udp-bind".into(), addr.to_string()));
            }
            if let Some(path) = &ingest.sensor_metadata {
                flags.push(("--sensor-metadata".into(), path.display().to_string()));
            }
        }
        if ingest.pace == Pace::Lockstep {
            let others: Vec<&str> = graph
                .nodes()
                .iter()
                .filter(|n| n.name != node.name)
                .map(|n| n.name.as_str())
                .collect();
            if !others.is_empty() {
                flags.push(("--credit-from".into(), others.join(",")));
            }
        }
    }
    let lockstep = graph
        .nodes()
        .iter()
        .filter_map(|n| n.ingest.as_ref())
        .any(|i| i.pace == Pace::Lockstep);
    if lockstep {
        // every edge keeps what a restarted consumer needs again, so a restart in lock-step
        // loses nothing (ARCHITECTURE.md, "A restarted stage gets its input again")
        let mut history = occ_stage::edges::restart_history_sweeps(graph.grid());
        if graph.mode() == occ_graph::Mode::Train {
            // and the futures that ingest sent ahead of the trainer: a restarted critic or
            // scorer gets them again, so the frames after the restart train whole
            history += train_lead_sweeps(graph);
        }
        let history = history.min(occ_stage::MAX_RESTART_HISTORY);
        flags.push(("--restart-history".into(), history.to_string()));
        if node.kind == NodeKind::Critic {
            // nothing waits for the critic's pace here: the metrics take every ray
            flags.push(("--max-rays".into(), "0".into()));
        }
    } else if node.kind == NodeKind::Critic && node.cpu_priority == CpuPriority::Idle {
        // In SCHED_IDLE it takes only the CPU the chain leaves, on any core: one thread
        // a core, so that it can use each core's idle time (ARCHITECTURE.md, "Who gets the
        // CPU").
        flags.push(("--threads".into(), idle_critic_threads().to_string()));
    }
    if graph.mode() == occ_graph::Mode::Train {
        // ingest runs `lead` sweeps ahead so that the critic and the scorer hold a frame's
        // future when its forecast arrives; every queue is deep enough for that lead
        let lead = train_lead_sweeps(graph);
        flags.push(("--queue-depth".into(), (lead + 2).to_string()));
        match node.kind {
            NodeKind::Ingest => {
                flags.push(("--credit-window".into(), (lead + 1).to_string()));
                // a training step may take long: never pass the trainer over
                flags.push((
                    "--credit-timeout-ms".into(),
                    TRAIN_CREDIT_TIMEOUT_MS.to_string(),
                ));
            }
            NodeKind::Scorer => flags.push(("--lead-sweeps".into(), lead.to_string())),
            _ => {}
        }
    }
    if let Some(forecaster) = &node.forecaster {
        let backend = match forecaster.backend {
            Backend::Persistence => "persistence",
            Backend::Onnx => "onnx",
            Backend::Trainable => "trainable",
        };
        flags.push(("--backend".into(), backend.into()));
        if let Some(model) = &forecaster.model {
            flags.push(("--model".into(), model.display().to_string()));
        }
        flags.push(("--threads".into(), forecaster.threads.to_string()));
        flags.push(("--variant".into(), forecaster.variant.name().into()));
    }
    if node.kind == NodeKind::Recorder {
        flags.push(("--graph-file".into(), graph.file().display().to_string()));
    }
    let mut out = Vec::with_capacity(flags.len() * 2);
    for (flag, value) in flags {
        if !names_flag(&node.args, &flag) && !out.contains(&flag) {
            out.push(flag);
            out.push(value);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn graph(text: &str) -> Graph {
        occ_graph::parse(std::path::Path::new("t.toml"), text).expect("graph parses")
    }

    const GRAPH: &str = r#"
[graph]
name = "t"
mode = "replay"
grid = "cpu"
[[node]]
name = "ingest"
kind = "ingest"
outputs = [{ service = "sweep", message = "sweep" }]
args = ["--pace=x2.0"]
[node.ingest]
source = "log"
log = "drive.mcap"
pace = "lockstep"
[[node]]
name = "voxelizer"
kind = "voxelizer"
inputs = [{ service = "sweep", message = "sweep" }]
outputs = [{ service = "bev", message = "bev_input" }]
[[node]]
name = "tool"
kind = "recorder"
inputs = [{ service = "bev", message = "bev_input" }]
"#;

    #[test]
    fn the_critic_takes_every_ray_in_lockstep_and_its_cap_and_every_core_in_real_time() {
        let text = include_str!("../../../deploy/replay.toml");
        let mut g = occ_graph::parse(std::path::Path::new("replay.toml"), text).expect("parses");
        let critic = |g: &Graph| stage_flags(g, g.node("critic").expect("critic")).join(" ");
        assert!(!critic(&g).contains("--max-rays"), "{}", critic(&g));
        // in SCHED_IDLE (replay.toml says so) one thread a core
        let threads = format!("--threads {}", idle_critic_threads());
        assert!(critic(&g).contains(&threads), "{}", critic(&g));
        g.set_ingest_pace(Pace::Lockstep);
        assert!(critic(&g).contains("--max-rays 0"), "{}", critic(&g));
        assert!(!critic(&g).contains("--threads"), "{}", critic(&g));
        let scorer = stage_flags(&g, g.node("scorer").expect("scorer")).join(" ");
        assert!(!scorer.contains("--max-rays"), "{scorer}");
    }

    #[test]
    fn train_edges_also_keep_the_futures_ingest_sent_ahead() {
        let g = graph(&TRAIN.replace("VARIANT", "ours"));
        // 9 sweeps of stacked history and the longest horizon's 30 sweeps of lead
        assert_eq!(train_lead_sweeps(&g), 30);
        for node in ["ingest", "voxelizer", "forecaster", "critic", "scorer"] {
            let flags = stage_flags(&g, g.node(node).expect("node")).join(" ");
            assert!(flags.contains("--restart-history 39"), "{node}: {flags}");
        }
    }

    #[test]
    fn lockstep_edges_keep_what_a_restarted_stage_needs_and_real_time_ones_nothing() {
        let g = graph(GRAPH);
        // the cpu profile stacks 5 sweeps 2 apart: 9 sweeps
        for node in ["ingest", "voxelizer", "tool"] {
            let flags = stage_flags(&g, g.node(node).expect("node")).join(" ");
            assert!(flags.contains("--restart-history 9"), "{node}: {flags}");
        }
        let mut realtime = g.clone();
        realtime.set_ingest_pace(Pace::Realtime);
        for node in ["ingest", "voxelizer", "tool"] {
            let flags = stage_flags(&realtime, realtime.node(node).expect("node")).join(" ");
            assert!(!flags.contains("--restart-history"), "{node}: {flags}");
        }
    }

    #[test]
    fn default_binaries_get_their_settings_and_args_override() {
        let g = graph(GRAPH);
        let ingest = stage_flags(&g, g.node("ingest").expect("ingest"));
        let joined = ingest.join(" ");
        assert!(joined.contains("--source log --log drive.mcap"), "{joined}");
        assert!(!joined.contains("--pace"), "args set --pace: {joined}");
        assert!(joined.contains("--credit-from voxelizer,tool"), "{joined}");
        assert!(!joined.contains("--points-topic"), "no names set: {joined}");
        let mut named = g.clone();
        named.set_ingest_topics(&occ_graph::LogNames {
            points_topic: Some("/velodyne_points".into()),
            ..Default::default()
        });
        let flags = stage_flags(&named, named.node("ingest").expect("ingest")).join(" ");
        assert!(flags.contains("--points-topic /velodyne_points"), "{flags}");
        let vox = stage_flags(&g, g.node("voxelizer").expect("voxelizer")).join(" ");
        assert!(vox.contains("--profile cpu"), "{vox}");
        assert!(vox.contains("--sweep sweep --bev-input bev"), "{vox}");
        // a node built by hand with another binary (a graph file cannot name one) gets
        // only its own args
        let mut tool = g.node("tool").expect("tool").clone();
        assert!(!stage_flags(&g, &tool).is_empty());
        tool.binary = "my-recorder".into();
        assert!(stage_flags(&g, &tool).is_empty());
    }

    #[test]
    fn the_graph_files_ego_box_goes_to_every_stage_that_uses_it() {
        let text = GRAPH.replace(
            "[graph]\n",
            "[graph]\nego_box = { x_min_m = -1.0, x_max_m = 1.0, y_min_m = -1.2, y_max_m = 3.5 }\n",
        );
        let g = graph(&text);
        let vox = stage_flags(&g, g.node("voxelizer").expect("voxelizer")).join(" ");
        assert!(vox.contains("--ego-box -1,1,-1.2,3.5"), "{vox}");
        let ingest = stage_flags(&g, g.node("ingest").expect("ingest")).join(" ");
        assert!(!ingest.contains("--ego-box"), "{ingest}");
        assert_eq!(g.grid().config().ego_box.y_min_m, -1.2);
        // without the override no flag
        let plain = graph(GRAPH);
        let vox = stage_flags(&plain, plain.node("voxelizer").expect("voxelizer")).join(" ");
        assert!(!vox.contains("--ego-box"), "{vox}");
    }

    #[test]
    fn flag_names_follow_message_types() {
        assert_eq!(service_flag(MessageType::BevInput), "--bev-input");
        assert!(names_flag(&["--pace=x2".into()], "--pace"));
        assert!(!names_flag(&["--paces".into()], "--pace"));
    }

    const TRAIN: &str = r#"
[graph]
name = "t"
mode = "train"
grid = "cpu"
[[node]]
name = "ingest"
kind = "ingest"
outputs = [{ service = "sweep", message = "sweep" }]
[node.ingest]
source = "log"
pace = "lockstep"
[[node]]
name = "voxelizer"
kind = "voxelizer"
inputs = [{ service = "sweep", message = "sweep" }]
outputs = [{ service = "bev", message = "bev_input" }]
[[node]]
name = "forecaster"
kind = "forecaster"
inputs = [
    { service = "bev", message = "bev_input" },
    { service = "g_occ", message = "grad_occ" },
    { service = "g_cost", message = "grad_cost" },
]
outputs = [{ service = "fc", message = "forecast" }]
[node.forecaster]
backend = "trainable"
variant = "VARIANT"
[[node]]
name = "critic"
kind = "critic"
inputs = [{ service = "fc", message = "forecast" }]
outputs = [{ service = "g_occ", message = "grad_occ" }]
[[node]]
name = "scorer"
kind = "scorer"
inputs = [{ service = "fc", message = "forecast" }]
outputs = [{ service = "g_cost", message = "grad_cost" }]
"#;

    #[test]
    fn variants_set_the_critic_loss_and_the_wired_gradients() {
        let flags = |variant: &str, node: &str| {
            let g = graph(&TRAIN.replace("VARIANT", variant));
            assert_eq!(g.forecaster_variant().name(), variant);
            stage_flags(&g, g.node(node).expect("node")).join(" ")
        };
        let f = flags("ours", "forecaster");
        assert!(
            f.contains("--grad-occ g_occ") && f.contains("--grad-cost g_cost"),
            "{f}"
        );
        assert!(f.contains("--variant ours"), "{f}");
        assert!(!flags("ours", "critic").contains("--variant"));
        let c = flags("ff", "critic");
        assert!(
            c.contains("--variant ff") && c.contains("--grad-occ g_occ"),
            "{c}"
        );
        for node in ["forecaster", "critic"] {
            let il = flags("il", node);
            assert!(
                !il.contains("--grad-occ"),
                "il wires no critic gradient: {il}"
            );
        }
        assert!(flags("il", "forecaster").contains("--grad-cost g_cost"));
        assert!(flags("il", "scorer").contains("--grad-cost g_cost"));
        assert!(flags("ff", "scorer").contains("--variant ff"));
        assert!(flags("il", "scorer").contains("--variant il"));
        assert!(!flags("il", "critic").contains("--variant"));
        assert!(!flags("ours", "scorer").contains("--variant"));
    }

    #[test]
    fn a_udp_source_reaches_ingest_with_its_address_and_metadata() {
        let text = GRAPH
            .replace("mode = \"replay\"", "mode = \"run\"")
            .replace(
                "pace = \"lockstep\"",
                "pace = \"realtime\"\nudp_bind = \"127.0.0.1:7600\"\nsensor_metadata = \"/etc/occ/s.json\"",
            );
        let text = text.replacen("source = \"log\"", "source = \"udp\"", 1);
        let g = graph(&text);
        let f = stage_flags(&g, g.node("ingest").expect("ingest")).join(" ");
        assert!(
            f.contains("--source udp")
                && f.contains("--udp-bind 127.0.0.1:7600")
                && f.contains("--sensor-metadata /etc/occ/s.json"),
            "{f}"
        );
    }

    #[test]
    fn poses_from_outside_reach_ingest_and_only_when_set() {
        let plain = graph(GRAPH);
        let f = stage_flags(&plain, plain.node("ingest").expect("ingest")).join(" ");
        assert!(!f.contains("--pose-service"), "{f}");
        let text = GRAPH.replace(
            "pace = \"lockstep\"",
            "pace = \"lockstep\"\npose_service = \"loc/pose\"\npose_max_age_ms = 150",
        );
        let g = graph(&text);
        let f = stage_flags(&g, g.node("ingest").expect("ingest")).join(" ");
        assert!(
            f.contains("--pose-service loc/pose") && f.contains("--pose-max-age-ms 150"),
            "{f}"
        );
    }
}
