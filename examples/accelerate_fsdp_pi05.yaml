# accelerate FSDP2 config for backbone=pi05 on several GPUs (a starting point: NOT run by this project yet,
# which had no GPU machine; on a CPU-only machine accelerate runs DDP instead of FSDP, measured on 2026-12-16).
# Usage: accelerate launch --config_file examples/accelerate_fsdp_pi05.yaml $(which lerobot-train) \
#          --policy.type=cfvla --policy.pi05_weights=lerobot/pi05_base ...
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 1
num_processes: 4
mixed_precision: "no"  # pi05_dtype=bfloat16 already holds the VLM and expert in bf16 (see README)
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  # the Gemma decoder layers (VLM and action expert) and the SigLIP encoder layers, one FSDP unit each
  fsdp_transformer_layer_cls_to_wrap: _PiGemmaDecoderLayerBase,SiglipEncoderLayer
  fsdp_state_dict_type: FULL_STATE_DICT  # lerobot-train saves model.safetensors from the full state dict
  fsdp_cpu_ram_efficient_loading: false
  fsdp_offload_params: false
  fsdp_reshard_after_forward: true
