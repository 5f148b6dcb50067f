"""ecoshift training: hybrid MPO + Retrace learner, sequence replay, ONNX policy export.

torch is imported only inside this package (the ``train`` extra). Importing ``training`` itself
does not import torch; the submodules ``networks``, ``losses``, ``learner`` and ``export`` do.
"""
