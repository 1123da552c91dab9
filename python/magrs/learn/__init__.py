"""Learning layer: PIRNet (``pirnet``: model, direct LM) and its training
(``train``). The only package that imports torch, always lazily, so that
``import magrs`` works without the ``[ml]`` extra."""
