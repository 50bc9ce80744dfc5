// The points read shared by the parent's read (read_points_grid) and the isolated reader's
// validation, which runs the same reads first on every PointDataGrid of an untrusted file: what
// the parent does with a file's points, the child has done before without crashing.
#pragma once
#include "common.h"
#include <openvdb/points/PointDataGrid.h>

namespace ffvdb {

// Every point of `pg` with the attributes fireflakes reads (errors name `path` and `grid`).
PointsC points_of(const openvdb::points::PointDataGrid &pg, const std::string &path, const std::string &grid);

// The same extraction, every value read and folded into the returned word, none kept (the
// isolated reader's validation: the parent's reads without the parent's copy).
uint64_t check_points(const openvdb::points::PointDataGrid &pg, const std::string &path, const std::string &grid);

} // namespace ffvdb
