"""Neural building blocks shared by several backends (NetVLAD pooling, graph layers, losses).

Importing them changes nothing: every backend that trains or runs a torch network calls
:func:`topocli.features.runtime.enable_determinism` when it is built.
"""
