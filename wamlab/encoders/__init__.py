"""wamlab.encoders — frozen encoders (semantic, reconstruction, geometry) and the text encoder.

Modules:
    text            instruction embeddings: MiniLM sentence embeddings (384-d, local wheel,
                    never downloads) with a deterministic hashing fallback; cached per instruction
    frames          the deterministic simulator frame corpus the visual encoders train on
    semantic        DINO-style self-distilled ViT: Being-M0.7's latent visual tokens (stand-in
                    for DINOv2; load real weights with ``get_encoder(..., weights=PATH)``)
    reconstruction  convolutional autoencoder: FLOMO's "video VAE" for frames and RGB scene flow
    geometry        ViT with register tokens trained to predict depth: LaST's VGGT registers
    objective       what the three encoders' training objectives share: modules that the one
                    training loop (``wamlab.train.train``) drives, a frame dataset
    registry        ``get_encoder(name, preset)``: cached and frozen; never trains unless asked
                    (``train_if_missing=True``, ``build_encoder``, or ``wamlab encoders build``)
"""
