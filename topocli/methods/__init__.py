"""Method code that two or more backends share: the retrieval, graph-localizer and
place-classifier bases, re-ranking, the temporal wrappers and the shared network layers
(``methods.layers``). A network that serves one backend lives in that backend's plugin."""
