"""A robot: its description (dimensions or CAD meshes), its validation, and the robot folder built from it.

A **description** (a JSON file, ``docs/robots.md``) says what a delta is: its `DeltaGeometry`
fields, or CAD meshes for the arm, the forearm rod and the platform with the points that place
them (`deltasim.cad`). `load_description` reads and checks one; `validate_geometry` refuses a
delta that cannot work before anything is built (no workspace below the base, a home pose outside
it or at a singularity, masses or lengths that are not physical, a gear of zero).

A **robot folder**, built by `write_robot_folder` (``deltasim model --geometry ROBOT.json --out
DIR``), is what every command runs: in the menagerie layout, ``delta.xml``, ``scene.xml``,
``assets/``, a README with the derived facts, and ``robot.json``, the folder's machine-readable
identity. `load_robot_folder` reads that identity back at run time (standard library and numpy
only: no trimesh, no MuJoCo) and refuses a folder whose files no longer match it.

One room per concept:

- `deltasim.robot.description`: reading and checking a description file;
- `deltasim.robot.checks`: what a delta must satisfy before it is built;
- `deltasim.robot.workspace`: the axis range, the derived home, the workspace envelope;
- `deltasim.robot.build`: building and writing a robot folder (build time);
- `deltasim.robot.readme`: the folder's README;
- `deltasim.robot.folder`: reading a folder back at run time, the robot of a logged run.

The names listed below are importable from `deltasim.robot`, each room imported when one of its
names is first asked for (`deltasim.lazy`); the library's own modules import them from their rooms.
"""

from deltasim.lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "build": ("WrittenRobot", "build_robot_files", "write_robot_folder"),
    "checks": ("ball_angles_deg", "validate_geometry"),
    "description": ("DESCRIPTION_FORMAT", "RobotDescription", "authors_description", "description_from_document", "load_description"),
    "folder": ("FOLDER_FORMAT", "IDENTITY_FILE", "README_FILE", "RobotFolder", "identity_hash", "is_authors_robot", "load_robot_folder",
               "robot_folder", "robot_of_run"),
    "readme": ("HoldingTorque", "readme_text"),
    "workspace": ("SingularPose", "WorkspaceEnvelope", "axis_range_m", "derived_home_m", "workspace_envelope"),
})
