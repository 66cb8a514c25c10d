"""Independent reference implementations the workbench is measured against."""
