"""The VLA: OpenVLA's architecture (Prismatic) with any registry encoder as its vision tower (docs/vla.md).

config.py      TowerConfig / LLMConfig / VLAConfig        presets.py   tiny and paper
tokenizer.py   OpenVLA's action tokenizer, q01/q99 normalisation, the tiny text tokenizer
tower.py       OpenVLA's DINOv2-reg + SigLIP tower; registry towers (DIFT-VLA: Robot-DIFT + S2-FPN)
model.py       VLAPolicy: projector, Llama, prompt, loss, greedy decoding, save / load
checkpoint.py  openvla/openvla-7b's names <-> ours        train.py / cli.py   `robot-dift train vla`
"""
