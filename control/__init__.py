"""pdlor.control"""
