"""The VLN-CE protocol and the paper's fusion depths: the one home of these numbers.

Action ids are HabitatSimActions': STOP=0, MOVE_FORWARD=1 (0.25 m), TURN_LEFT=2, TURN_RIGHT=3
(15° each). An episode succeeds when the agent calls STOP strictly closer than
`SUCCESS_DISTANCE` metres (geodesic) to the goal; it fails after `MAX_STEPS` actions without STOP.
"""

STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
ACTION_NAMES = ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")  # indexed by action id
FORWARD_STEP_M = 0.25  # metres one MOVE_FORWARD moves (VLN-CE); the agent's odometry counts these
TURN_ANGLE_DEG = 15.0  # degrees one TURN_LEFT / TURN_RIGHT rotates (VLN-CE)

SUCCESS_DISTANCE = 3.0  # metres, strict (VLN-CE)
MAX_STEPS = 500  # the VLN-CE episode step limit
DEFAULT_CAMERA_PRESET = "vlnce_224"  # the VLN-CE R2R camera: RGB 224x224, HFOV 90
FUSION_DEPTHS = (11, 17, 23)  # the GFM aggregator depths fused into the VLM (paper §III-B)
# what a sub-goal head can predict → the per-frame trajectory field holding it (adageovln.envs.world.subgoals)
SUBGOAL_FIELDS = {"rooms": "subgoal_rooms", "room_words": "subgoal_rooms", "turns": "route_turns",
                  "distance": "goal_distance_bins", "here": "here_rooms", "goal_view": "goal_in_view",
                  "door_next": "door_next"}
HERE_ROOMS_FIELD = SUBGOAL_FIELDS["here"]  # the room the agent stands in at each frame: also the room hints' source
# which room a room hint names (`ProcessorConfig.room_source`) → the per-frame trajectory field holding it:
# the room the agent stands in, or the room its route enters next (an oracle that knows the route)
ROOM_HINT_FIELDS = {"here": HERE_ROOMS_FIELD, "next": SUBGOAL_FIELDS["rooms"]}

# the VLM decoder's token mixers, each a unit repeated over the layers ("linear_attention" is Gated-
# DeltaNet; adageovln.policy.vlm.text_layer_types): "hybrid" is Qwen3.5's own pattern and writes
# nothing (the config's default); the others are issue 17's controls. With "full_attention" a word of
# the instruction can reach any later turn at every layer; "linear_first" and "alternating" keep a
# Gated-DeltaNet layer at the bottom, whose state favours the newest tokens, under attention layers
# that can still read the words.
TEXT_LAYER_PATTERNS = {
    "hybrid": None,
    "full_attention": ("full_attention",),
    "linear_first": ("linear_attention", "full_attention", "full_attention", "full_attention"),
    "alternating": ("linear_attention", "full_attention"),
}

# how a dialogue turn is wrapped (ProcessorConfig.turn_style): "chat" as a Qwen chat message (the
# user header, then the assistant header before the answer: 13 tokens of the compact vocabulary per
# turn), "compact" with neither (the answer follows the turn's query text), for a VLM from scratch
TURN_STYLES = ("chat", "compact")

# where the instruction-match loss takes another path's instruction from (training.instruction_match)
MATCH_NEGATIVES = ("siblings", "scene", "both")
