"""prowam_model: SS-DTPE progress encoder and the joint video-action WAM with HPIM.

Built in later issues; the package exists so that the layout is stable.
"""
