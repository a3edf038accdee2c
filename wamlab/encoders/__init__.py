"""wamlab.encoders — frozen encoders (semantic, reconstruction, geometry) and the text encoder.

Modules:
    text   instruction embeddings: MiniLM sentence embeddings (384-d, local wheel, never
           downloads) with a deterministic hashing fallback; cached per instruction
"""
