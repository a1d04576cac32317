"""Batch keys and fixed names shared by data, training, evaluation and serving.

Observation batches (what a policy consumes) and training batches (what a dataset yields) use
these keys and shapes; B = batch, To = observation horizon, V = camera views, H = prediction
horizon, Da = action dim, Ds = state dim.
"""

PROG = "robot-dift"  # the command's name (`robot-dift COMMAND`); the paper's encoder shares the spelling
OBS_IMAGES = "observation.images"  # (B, To, V, 3, h, w) uint8, views in the policy's camera order
OBS_STATE = "observation.state"  # (B, To, Ds) float32, optional (off in the paper's preset)
OBS_ENV_STATE = "observation.environment_state"  # (B, To, Dz) privileged sim state: oracle policies only
TASK = "task"  # list[str] of length B: the language instruction
ACTION = "action"  # (B, H, Da) float32, raw (unnormalised) actions
ACTION_IS_PAD = "action_is_pad"  # (B, H) bool, True where the window ran outside the episode (either end)
OBS_IS_PAD = "observation_is_pad"  # (B, To) bool, True where the window ran before the episode
OBS_FEATURES = "observation.features"  # {map: (B, To, V, C, H, W)} cached frozen-backbone maps (Stage II)
OBS_LATENTS = "observation.latents"  # (B, To, V, c, h, w) float, cached VAE latents instead of images
EPISODE_INDEX = "episode_index"  # (B,) int64, the window's episode (reader order)
FRAME_INDEX = "frame_index"  # (B, To) int64, the observed frames (edge-clamped), for cache lookup

# Decoder taps of the SD U-Net, numbered as in CleanDIFT / the paper (docs/facts.md section 1).
UNET_MAP_NAMES = ("mid", "us1", "us2", "us3", "us4", "us5", "us6", "us7", "us8", "us9", "us10")
DEFAULT_FPN_MAPS = ("us3", "us6", "us8")
# precisions of the deployed path (`policy.inference.DTYPES` maps them to torch dtypes; fp16 needs CUDA);
# "auto" is resolved by robot_dift.precision (bf16 only where the device computes it natively)
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
# closed-loop evaluation measures the policy as trained: its "auto" prefers fp32 on every device, so a
# grid cell means the same on every machine (`--dtype bf16` evaluates the bf16 deployed path)
EVAL_PREFERS = "fp32"
# serving prefers the fastest exact-enough path: bf16 where the device computes it natively
SERVE_PREFERS = "bf16"
