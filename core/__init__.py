"""Radiosity core: hierarchical radiosity and the link-reusing local pass, in numpy.

Pure Python + numpy + embreex (+ OpenImageIO for image files). This package never imports bpy, so
it runs in tests, benchmarks and render-farm workers without Blender.
"""
