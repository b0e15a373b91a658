"""``aeromap serve``: a processing node that speaks NodeODM's HTTP API (WebODM, PyODM and
ClusterODM drive it unchanged), with a web app of its own.

=================  ==============================================================
:mod:`.store`      the job store: tasks, options and status in SQLite (WAL)
:mod:`.options`    NodeODM's option list and its mapping onto ``aeromap map``
:mod:`.uploads`    multipart uploads streamed into a task's folder, names checked
:mod:`.runner`     the queue: one process group per task, cancel, resume on restart
:mod:`.job`        what runs in a task's process: the map, its tiles, ``all.zip``
:mod:`.results`    ``all.zip`` in ODM's layout
:mod:`.api`        the FastAPI application
=================  ==============================================================

A task's folder (``DATA/tasks/<uuid>/``)::

    images/            the uploaded photos (and gcp_list.txt, geo.txt)
    map/               aeromap map's project: orthophoto.tif, dtm.tif, report.json, stages/
    web/               XYZ tiles and the offline viewer
    all.zip            the results in ODM's layout
    task_output.txt    the console output, one line per element of ``/task/{uuid}/output``
    progress.json      the stage being run and its counts
"""
