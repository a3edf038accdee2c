"""wamlab.nn — the shared building blocks every model reuses (one home per concept).

Modules:
    flow       the one flow-matching convention (tau = 0 data, tau = 1 noise), time
               samplers, masked losses, Euler sampling with shift and per-step hooks
    embed      DiT timestep embedding, adaLN modulation, sinusoidal 1-D/2-D positions
    attention  SDPA attention with optional probability capture, group/chunk/branch masks
    rope       multi-axis rotary embedding (LaST 1.0's 4D-RoPE; 1 axis = standard RoPE)
    transformer FeedForward and the dense (adaLN-Zero) TransformerBlock
    mot        Mixture-of-Transformers block (Being-M0.7 §3.3)
    moe        task-routed MoE FFN (LaST 1.0 §III-B.2)
    sparsemax  sparsemax with its exact gradient (RISE Eq. 14)
    vision     small convolutional image encoders (spatial-softmax keypoints / tokens)
"""

from wamlab.nn import attention, embed, flow, moe, mot, rope, sparsemax, transformer, vision

__all__ = ["attention", "embed", "flow", "moe", "mot", "rope", "sparsemax", "transformer", "vision"]
