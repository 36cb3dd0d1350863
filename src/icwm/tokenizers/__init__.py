"""icwm.tokenizers"""
