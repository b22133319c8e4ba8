"""prowam_model: stage 1, the SS-DTPE progress encoder (``progress/``), and stage 2, the joint
video-action WAM with HPIM (``wam/``); shared: ``text``, ``episodes``, ``checkpoint``,
``distributed`` and ``training`` (the loop skeleton). Models live apart from their trainers:
``progress/model.py`` and ``wam/model.py`` build and load; ``*/train.py`` train.
"""
