"""The paper's protocol: reproduce (its tables and figures), the demo, the report, the tracking
evaluation and the occlusion experiment."""
