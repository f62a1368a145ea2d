"""The Open3D app (app.py: run_gui), split by job: window and panels (window.py), the 3D view (view3d.py),
the controller (controller.py), the automation harness (automation.py) and display probing (screen.py);
settings state (settings.py), the scene/field/query model (model.py) and the background worker (worker.py)."""
