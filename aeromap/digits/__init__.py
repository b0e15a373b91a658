"""Seven-segment displays seen by a drone camera: read them in photos, frames and videos.

Independent of the mapping core. ``image`` reads one image, ``face`` finds and rectifies a
panel's face, ``static`` is the landed method (integrated frames, robust corners, homography,
templates), ``skeleton`` the skeleton features of a hovering camera, ``sequence`` tracks a panel
over frames and votes per period, ``simulate`` renders synthetic panel videos with their truth.
"""
