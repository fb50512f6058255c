"""pdlor.learning"""
