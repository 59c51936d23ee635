"""Neural building blocks shared by several backends (NetVLAD pooling, graph layers, losses)."""
