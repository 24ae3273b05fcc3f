"""runtime.fusion"""
