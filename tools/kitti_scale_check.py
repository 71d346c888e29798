"""Independent check of the KITTI snippet's ground-truth scale against its stereo calibration.

OpenCV SGBM depth on the left/right pair of frame k (with the calib.txt focal length and
baseline), ORB matches into frame k+1, PnP-RANSAC: the translation this gives, over the
ground-truth translation between the two poses. A ratio near 1 means images, calibration and
poses agree; measured 2026-12-13: median 1.137 over frames 0, 5, ..., 45 (densa's stereo
path runs 7-10 % long on the same data).

Usage: python3 tools/kitti_scale_check.py [DIR]   (needs numpy and opencv-python-headless)
"""
import sys
import cv2, numpy as np
D=(sys.argv[1] if len(sys.argv)>1 else '../shared/data/kitti_odometry_snippet/KITTI_sequence_2').rstrip('/')+'/'
C=np.loadtxt(D+'calib.txt')
P=np.loadtxt(D+'poses.txt').reshape(-1,3,4)
fx=C[0,0]; cx=C[0,2]; cy=C[0,6]; b=-C[1,3]/C[1,0]
K=np.array([[fx,0,cx],[0,fx,cy],[0,0,1]])
sgbm=cv2.StereoSGBM_create(minDisparity=0,numDisparities=128,blockSize=5,P1=8*25,P2=32*25,uniquenessRatio=10,speckleWindowSize=100,speckleRange=2)
orb=cv2.ORB_create(3000); bf=cv2.BFMatcher(cv2.NORM_HAMMING,crossCheck=True)
ratios=[]
for k in range(0,50,5):
    L=cv2.imread(D+'image_l/%06d.png'%k,0); Rr=cv2.imread(D+'image_r/%06d.png'%k,0); L1=cv2.imread(D+'image_l/%06d.png'%(k+1),0)
    disp=sgbm.compute(L,Rr).astype(np.float32)/16
    k0,d0=orb.detectAndCompute(L,None); k1,d1=orb.detectAndCompute(L1,None)
    m=bf.match(d0,d1)
    obj=[];img=[]
    for mm in m:
        u,v=k0[mm.queryIdx].pt; dd=disp[int(round(v)),int(round(u))]
        if dd>2:
            z=fx*b/dd; obj.append([(u-cx)*z/fx,(v-cy)*z/fx,z]); img.append(k1[mm.trainIdx].pt)
    ok,rv,tv,inl=cv2.solvePnPRansac(np.array(obj),np.array(img),K,None,reprojectionError=1.0)
    t_est=np.linalg.norm(tv)
    T0=np.vstack([P[k],[0,0,0,1]]); T1=np.vstack([P[k+1],[0,0,0,1]])
    rel=np.linalg.inv(T1)@T0; t_gt=np.linalg.norm(rel[:3,3])
    ratios.append(t_est/t_gt); print(k, "pnp %.3f gt %.3f ratio %.3f inliers %d"%(t_est,t_gt,t_est/t_gt,len(inl)))
print("median ratio", np.median(ratios))
