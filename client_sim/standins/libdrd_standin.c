/* Stand-in for Force Dimension's libdrd: just the calls cohaptic's adapter makes through
 * forcedimension-core (SDK version, open/close, enable force, position, set force,
 * errors, system name). Positions in metres as on a delta/omega. The wrapper binds many
 * more symbols at import; the test build adds stubs for those that fail if called.
 * The device is polled: each dhdGetPosition is one servo tick of the hand.
 */
#include "standin_hand.h"

#define DHD_ERROR_COM 2
#define DHD_ERROR_NO_DEVICE_FOUND 5
#define MAX_FORCE_N 12.0
#define HAND_N_PER_M 200.0

static int last_error = 0;
static int opened = 0, force_enabled = 0;

int dhdGetSDKVersion(int *major, int *minor, int *release, int *revision) {
    *major = 3; *minor = 17; *release = 0; *revision = 0;
    return 0;
}
int dhdErrorGetLast(void) { return last_error; }
const char *dhdErrorGetLastStr(void) {
    return last_error == DHD_ERROR_COM ? "communication error between the host and the device"
         : last_error == DHD_ERROR_NO_DEVICE_FOUND ? "no compatible Force Dimension device found"
         : "no error";
}
int dhdOpen(void) {
    sh_read_control();
    if (sh_unplugged) { last_error = DHD_ERROR_NO_DEVICE_FOUND; return -1; }
    opened = 1; force_enabled = 0; last_error = 0;
    return 0;
}
int dhdClose(char id) { (void)id; opened = 0; return 0; }
int dhdEnableForce(unsigned char on, char id) { (void)id; force_enabled = on; return 0; }
const char *dhdGetSystemName(char id) { (void)id; return "delta.3 (stand-in libdrd)"; }
int dhdGetPosition(double *px, double *py, double *pz, char id) {
    (void)id;
    sh_tick(HAND_N_PER_M);
    if (!opened || sh_unplugged) { last_error = DHD_ERROR_COM; return -1; }
    *px = sh_pos[0]; *py = sh_pos[1]; *pz = sh_pos[2];
    return 0;
}
int dhdSetForce(double fx, double fy, double fz, char id) {
    (void)id;
    double f[3] = {fx, fy, fz}, z[3] = {0, 0, 0};
    if (!opened || sh_unplugged) { last_error = DHD_ERROR_COM; sh_render(z, MAX_FORCE_N); return -1; }
    sh_render(force_enabled ? f : z, MAX_FORCE_N);
    return 0;
}
