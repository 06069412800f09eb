"""The VBM-Net policy: stage 1 (equivariant Transporter, K x H x W feasibility) and stage 2 (selection)."""
