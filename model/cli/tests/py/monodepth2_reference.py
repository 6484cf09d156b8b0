#!/usr/bin/env python3
"""An independent reference for `monodist export-gt` and `monodist evaluate`: Monodepth2's own
code paths (kitti_utils.generate_depth_map, export_gt_depth.py, evaluate_depth.py), restated
with numpy (and cv2 for the resize, as Monodepth2 uses it).

  monodepth2_reference.py export-gt --data-path ROOT --split FILE --out gt.npz
  monodepth2_reference.py evaluate --gt gt.npz --pred-disps pred.npy --protocol eigen --out m.json
  monodepth2_reference.py evaluate --make3d-root DIR --pred-disps pred.npy --protocol make3d --out m.json

Make3D follows the code Monodepth2's authors posted in its issue #89 (needs scipy for .mat);
make3d_authors the SRD authors' evaluate_depth_make3d.py (whole grids, gt > 0, 1e-3..80 m).

Ground-truth files hold one H x W float32 array per split line named 000000, 000001, ...
(the layout `monodist export-gt` writes; Monodepth2 pickles a list instead).
"""
import argparse
import json
import os
from collections import Counter

import cv2
import numpy as np

MIN_DEPTH = 1e-3
MAX_DEPTH = 80


def read_calib_file(path):
    float_chars = set("0123456789.e+- ")
    data = {}
    with open(path, "r") as f:
        for line in f.readlines():
            key, value = line.split(":", 1)
            value = value.strip()
            data[key] = value
            if float_chars.issuperset(value):
                try:
                    data[key] = np.array(list(map(float, value.split(" "))))
                except ValueError:
                    pass
    return data


def sub2ind(matrix_size, row_sub, col_sub):
    m, n = matrix_size
    return row_sub * (n - 1) + col_sub - 1


def generate_depth_map(calib_dir, velo_filename, cam=2, vel_depth=False):
    cam2cam = read_calib_file(os.path.join(calib_dir, "calib_cam_to_cam.txt"))
    velo2cam = read_calib_file(os.path.join(calib_dir, "calib_velo_to_cam.txt"))
    velo2cam = np.hstack((velo2cam["R"].reshape(3, 3), velo2cam["T"][..., np.newaxis]))
    velo2cam = np.vstack((velo2cam, np.array([0, 0, 0, 1.0])))
    im_shape = cam2cam["S_rect_02"][::-1].astype(np.int32)
    R_cam2rect = np.eye(4)
    R_cam2rect[:3, :3] = cam2cam["R_rect_00"].reshape(3, 3)
    P_rect = cam2cam["P_rect_0" + str(cam)].reshape(3, 4)
    P_velo2im = np.dot(np.dot(P_rect, R_cam2rect), velo2cam)

    velo = np.fromfile(velo_filename, dtype=np.float32).reshape(-1, 4)
    velo[:, 3] = 1.0
    velo = velo[velo[:, 0] >= 0, :]

    velo_pts_im = np.dot(P_velo2im, velo.T).T
    velo_pts_im[:, :2] = velo_pts_im[:, :2] / velo_pts_im[:, 2][..., np.newaxis]
    if vel_depth:
        velo_pts_im[:, 2] = velo[:, 0]

    velo_pts_im[:, 0] = np.round(velo_pts_im[:, 0]) - 1
    velo_pts_im[:, 1] = np.round(velo_pts_im[:, 1]) - 1
    val_inds = (velo_pts_im[:, 0] >= 0) & (velo_pts_im[:, 1] >= 0)
    val_inds = val_inds & (velo_pts_im[:, 0] < im_shape[1]) & (velo_pts_im[:, 1] < im_shape[0])
    velo_pts_im = velo_pts_im[val_inds, :]

    depth = np.zeros((im_shape[:2]))
    depth[velo_pts_im[:, 1].astype(int), velo_pts_im[:, 0].astype(int)] = velo_pts_im[:, 2]

    inds = sub2ind(depth.shape, velo_pts_im[:, 1], velo_pts_im[:, 0])
    dupe_inds = [item for item, count in Counter(inds).items() if count > 1]
    for dd in dupe_inds:
        pts = np.where(inds == dd)[0]
        x_loc = int(velo_pts_im[pts[0], 0])
        y_loc = int(velo_pts_im[pts[0], 1])
        depth[y_loc, x_loc] = velo_pts_im[pts, 2].min()
    depth[depth < 0] = 0
    return depth


def export_gt(args):
    with open(args.split) as f:
        lines = [l for l in f.read().splitlines() if l.strip()]
    gt_depths = {}
    for i, line in enumerate(lines):
        folder, frame_id, _ = line.split()
        frame_id = int(frame_id)
        calib_dir = os.path.join(args.data_path, folder.split("/")[0])
        velo_filename = os.path.join(args.data_path, folder, "velodyne_points/data", "{:010d}.bin".format(frame_id))
        gt_depth = generate_depth_map(calib_dir, velo_filename, 2, True)
        gt_depths["{:06d}".format(i)] = gt_depth.astype(np.float32)
    np.savez_compressed(args.out, **gt_depths)


def compute_errors(gt, pred):
    thresh = np.maximum((gt / pred), (pred / gt))
    a1 = (thresh < 1.25).mean()
    a2 = (thresh < 1.25 ** 2).mean()
    a3 = (thresh < 1.25 ** 3).mean()
    rmse = (gt - pred) ** 2
    rmse = np.sqrt(rmse.mean())
    rmse_log = (np.log(gt) - np.log(pred)) ** 2
    rmse_log = np.sqrt(rmse_log.mean())
    abs_rel = np.mean(np.abs(gt - pred) / gt)
    sq_rel = np.mean(((gt - pred) ** 2) / gt)
    return abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3


def compute_errors_make3d(gt, pred):
    rmse = (gt - pred) ** 2
    rmse = np.sqrt(rmse.mean())
    rmse_log = (np.log10(gt) - np.log10(pred)) ** 2
    rmse_log = np.sqrt(rmse_log.mean())
    abs_rel = np.mean(np.abs(gt - pred) / gt)
    sq_rel = np.mean(((gt - pred) ** 2) / gt)
    return abs_rel, sq_rel, rmse, rmse_log


def evaluate_make3d(args):
    import scipy.io

    main_path = args.make3d_root
    with open(os.path.join(main_path, "make3d_test_files.txt")) as f:
        test_filenames = f.read().splitlines()
    test_filenames = [x[4:-4] for x in test_filenames]
    depths_gt = []
    for filename in test_filenames:
        mat = scipy.io.loadmat(os.path.join(main_path, "Gridlaserdata", "depth_sph_corr-{}.mat".format(filename)))
        depths_gt.append(mat["Position3DGrid"][:, :, 3])
    depths_gt_cropped = [x[(55 - 21) // 2:(55 + 21) // 2, :] for x in depths_gt]
    pred_disps = np.load(args.pred_disps)
    errors = []
    for i in range(len(test_filenames)):
        depth_gt = depths_gt_cropped[i]
        depth_pred = 1 / pred_disps[i]
        depth_pred = cv2.resize(depth_pred, depth_gt.shape[::-1], interpolation=cv2.INTER_NEAREST)
        mask = np.logical_and(depth_gt > 0, depth_gt < 70)
        depth_gt = depth_gt[mask]
        depth_pred = depth_pred[mask]
        depth_pred *= np.median(depth_gt) / np.median(depth_pred)
        depth_pred[depth_pred > 70] = 70
        errors.append(compute_errors_make3d(depth_gt, depth_pred))
    mean_errors = np.mean(errors, 0)
    names = ["abs_rel", "sq_rel", "rmse", "rmse_log10"]
    with open(args.out, "w") as f:
        json.dump({"images": len(errors), "metrics": {n: float(v) for n, v in zip(names, mean_errors)}}, f, indent=2)


def read_make3d_grids(root):
    """The whole depth grids of the SRD authors' Make3D evaluation, in sorted name order."""
    import scipy.io

    names = sorted(f[4:-4] for f in os.listdir(os.path.join(root, "Test134")) if f.startswith("img-"))
    return [scipy.io.loadmat(os.path.join(root, "Gridlaserdata", "depth_sph_corr-{}.mat".format(n)))
            ["Position3DGrid"][:, :, 3] for n in names]


def evaluate(args):
    if args.protocol == "make3d":
        return evaluate_make3d(args)
    if args.protocol == "make3d_authors":
        # The authors' evaluate_depth_make3d.py: its mask is KITTI's benchmark one (gt > 0).
        gt_depths = read_make3d_grids(args.make3d_root)
    else:
        archive = np.load(args.gt)
        gt_depths = [archive["{:06d}".format(i)] for i in range(len(archive.files))]
    pred_disps = np.load(args.pred_disps)
    errors = []
    ratios = []
    for i in range(pred_disps.shape[0]):
        gt_depth = gt_depths[i]
        gt_height, gt_width = gt_depth.shape[:2]
        pred_disp = pred_disps[i]
        pred_disp = cv2.resize(pred_disp, (gt_width, gt_height))
        pred_depth = 1 / pred_disp
        if args.protocol == "eigen":
            mask = np.logical_and(gt_depth > MIN_DEPTH, gt_depth < MAX_DEPTH)
            crop = np.array([0.40810811 * gt_height, 0.99189189 * gt_height,
                             0.03594771 * gt_width, 0.96405229 * gt_width]).astype(np.int32)
            crop_mask = np.zeros(mask.shape)
            crop_mask[crop[0]:crop[1], crop[2]:crop[3]] = 1
            mask = np.logical_and(mask, crop_mask)
        else:
            mask = gt_depth > 0
        pred_depth = pred_depth[mask]
        gt_depth = gt_depth[mask]
        pred_depth *= args.pred_depth_scale_factor
        if not args.disable_median_scaling:
            ratio = np.median(gt_depth) / np.median(pred_depth)
            ratios.append(ratio)
            pred_depth *= ratio
        pred_depth[pred_depth < MIN_DEPTH] = MIN_DEPTH
        pred_depth[pred_depth > MAX_DEPTH] = MAX_DEPTH
        errors.append(compute_errors(gt_depth, pred_depth))
    result = {"images": len(errors)}
    if not args.disable_median_scaling:
        ratios = np.array(ratios)
        med = np.median(ratios)
        result["scale_ratio_median"] = float(med)
        result["scale_ratio_std"] = float(np.std(ratios / med))
    mean_errors = np.array(errors).mean(0)
    names = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"]
    result["metrics"] = {n: float(v) for n, v in zip(names, mean_errors)}
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    gt = commands.add_parser("export-gt")
    gt.add_argument("--data-path", required=True)
    gt.add_argument("--split", required=True)
    gt.add_argument("--out", required=True)
    ev = commands.add_parser("evaluate")
    ev.add_argument("--gt")
    ev.add_argument("--make3d-root")
    ev.add_argument("--pred-disps", required=True)
    ev.add_argument("--protocol", choices=["eigen", "eigen_benchmark", "make3d", "make3d_authors"], default="eigen")
    ev.add_argument("--pred-depth-scale-factor", type=float, default=1.0)
    ev.add_argument("--disable-median-scaling", action="store_true")
    ev.add_argument("--out", required=True)
    args = parser.parse_args()
    {"export-gt": export_gt, "evaluate": evaluate}[args.command](args)


if __name__ == "__main__":
    main()
