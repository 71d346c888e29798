"""Independent checks of the KITTI snippet's ground-truth scale against its stereo calibration.

All three use OpenCV SGBM depth from the left/right pair with the calib.txt focal length and
baseline (0.5372 m), and none uses densa:

1. Per pair: ORB matches from frame k into frame k+1, PnP-RANSAC on the SGBM depths; the
   translation this gives over the ground-truth translation between the two poses.
2. Camera height: a RANSAC plane through the SGBM points of the road ahead (rows 260-375,
   columns 350-899). KITTI's cameras are mounted 1.65 m above the road (Geiger et al., the
   setup page), so a measured height near it says the calibration's scale is right.
3. The PnP steps chained into a trajectory of all 51 frames: ATE against the ground truth with
   SE3 and Sim3 alignment (Umeyama, as evo does), and the Sim3 scale. With `--est FILE` (a
   TUM trajectory, e.g. densa's trajectory.tum), the same for that trajectory, and its ATE
   against the OpenCV one.

The figures it gives on the snippet, and what they say about its poses, are in
docs/experiments.md ("KITTI").

Usage: python3 tools/kitti_scale_check.py [DIR] [--est trajectory.tum]
(needs numpy and opencv-python-headless; DIR defaults to the snippet in ../shared/data)
"""
import argparse

import cv2
import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("dir", nargs="?", default="../shared/data/kitti_odometry_snippet/KITTI_sequence_2")
ap.add_argument("--est", help="a TUM trajectory of the same 51 frames to score as well")
args = ap.parse_args()
D = args.dir.rstrip("/") + "/"
C = np.loadtxt(D + "calib.txt")
P = np.loadtxt(D + "poses.txt").reshape(-1, 3, 4)
fx = C[0, 0]; cx = C[0, 2]; cy = C[0, 6]; b = -C[1, 3] / C[1, 0]
K = np.array([[fx, 0, cx], [0, fx, cy], [0, 0, 1.0]])
sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=128, blockSize=5, P1=8 * 25,
                             P2=32 * 25, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2)
orb = cv2.ORB_create(3000)
bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
gray = lambda side, k: cv2.imread(D + "image_%s/%06d.png" % (side, k), 0)
disparity = lambda k: sgbm.compute(gray("l", k), gray("r", k)).astype(np.float32) / 16
rng = np.random.default_rng(0)


def pnp_step(k):
    """cam_{k+1} from cam_k (4x4) from SGBM depth of frame k and ORB matches into k+1."""
    disp = disparity(k)
    k0, d0 = orb.detectAndCompute(gray("l", k), None)
    k1, d1 = orb.detectAndCompute(gray("l", k + 1), None)
    obj, img = [], []
    for m in bf.match(d0, d1):
        u, v = k0[m.queryIdx].pt
        d = disp[int(round(v)), int(round(u))]
        if d > 2:
            z = fx * b / d
            obj.append([(u - cx) * z / fx, (v - cy) * z / fx, z])
            img.append(k1[m.trainIdx].pt)
    _, rv, tv, _ = cv2.solvePnPRansac(np.array(obj), np.array(img), K, None,
                                      reprojectionError=1.0, iterationsCount=2000)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rv)[0]
    T[:3, 3] = tv[:, 0]
    return T


def road_height(k):
    """Distance from the camera to a RANSAC plane through the road's SGBM points."""
    disp = disparity(k)
    v, u = np.mgrid[260:376, 350:900]
    d = disp[260:376, 350:900]
    m = d > 3
    z = fx * b / d[m]
    pts = np.stack([(u[m] - cx) * z / fx, (v[m] - cy) * z / fx, z], 1)
    best = (0, None, None)
    for _ in range(500):
        s = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        inl = np.abs(pts @ n - n @ s[0]) < 0.05
        if inl.sum() > best[0]:
            best = (inl.sum(), n, n @ s[0])
    q = pts[np.abs(pts @ best[1] - best[2]) < 0.05]
    mu = q.mean(0)
    normal = np.linalg.svd(q - mu, full_matrices=False)[2][2]
    return abs(normal @ mu)


def umeyama_ate(est, ref, scale):
    """ATE RMSE of positions `est` aligned to `ref` (SE3, or Sim3 with `scale`), and the scale."""
    me, mr = est.mean(0), ref.mean(0)
    X, Y = est - me, ref - mr
    U, s, Vt = np.linalg.svd(Y.T @ X / len(est))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    c = (s * np.diag(S)).sum() / X.var(0).sum() if scale else 1.0
    err = c * (R @ est.T).T + (mr - c * R @ me) - ref
    return np.sqrt((err ** 2).sum(1).mean()), c


steps = [pnp_step(k) for k in range(len(P) - 1)]
gt_rel = lambda k: np.linalg.norm((np.linalg.inv(np.vstack([P[k + 1], [0, 0, 0, 1]]))
                                   @ np.vstack([P[k], [0, 0, 0, 1]]))[:3, 3])
ratios = [np.linalg.norm(steps[k][:3, 3]) / gt_rel(k) for k in range(0, 50, 5)]
for k, r in zip(range(0, 50, 5), ratios):
    print("frame %2d: PnP translation / ground truth %.3f" % (k, r))
print("1. median PnP / ground-truth ratio %.3f" % np.median(ratios))
heights = [road_height(k) for k in range(0, len(P), 5)]
print("2. camera height above the road [m]: %s (KITTI: 1.65)" % " ".join("%.3f" % h for h in heights))
T = np.eye(4)
vo = [T[:3, 3].copy()]
for step in steps:
    T = T @ np.linalg.inv(step)
    vo.append(T[:3, 3].copy())
vo = np.array(vo)
gt = P[:, :, 3]
for name, traj in [("OpenCV stereo odometry", vo)] + (
        [(args.est, np.loadtxt(args.est)[:, 1:4])] if args.est else []):
    se3, _ = umeyama_ate(traj, gt, False)
    sim3, c = umeyama_ate(traj, gt, True)
    print("3. %s against the ground truth: ATE %.3f m SE3, %.3f m Sim3 (scale %.4f)" % (name, se3, sim3, c))
if args.est:
    est = np.loadtxt(args.est)[:, 1:4]
    print("   %s against the OpenCV odometry: ATE %.3f m SE3, Sim3 scale %.4f"
          % (args.est, umeyama_ate(est, vo, False)[0], umeyama_ate(est, vo, True)[1]))
