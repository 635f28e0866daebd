"""Finding and naming left-out physics: locate, diagnose, synthetic recordings with a concealed
mechanism, and the trials that prove the diagnosis.
"""
