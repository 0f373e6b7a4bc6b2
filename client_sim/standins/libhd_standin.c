/* Stand-in for OpenHaptics' libHD.so: just the calls pyOpenHaptics makes for a
 * Geomagic Touch (init, enable force, the servo scheduler with an asynchronous callback,
 * frames, current transform, current force, errors, strings). Positions in millimetres
 * as on the Touch; the servo thread runs at 1 kHz and calls the scheduled callbacks.
 */
#include <pthread.h>
#include <time.h>
#include "standin_hand.h"

typedef unsigned int HHD;
typedef unsigned int HDenum;
typedef unsigned int HDCallbackCode;
typedef HDCallbackCode (*HDSchedulerCallback)(void *);
typedef struct { unsigned int errorCode; int internalErrorCode; HHD hHD; } HDErrorInfo;

#define HD_INVALID_HANDLE 0xFFFFFFFFu
#define HD_COMM_ERROR 0x0302
#define HD_INVALID_ENUM 0x0101
#define HD_CURRENT_POSITION 0x2050
#define HD_CURRENT_TRANSFORM 0x2052
#define HD_NOMINAL_MAX_FORCE 0x2603
#define HD_CURRENT_FORCE 0x2700
#define HD_FORCE_OUTPUT 0x4000
#define HD_DEVICE_MODEL_TYPE 0x2501
#define HD_DEVICE_VENDOR 0x2503
#define MAX_FORCE_N 3.3
#define HAND_N_PER_MM 0.2

static HDSchedulerCallback cbs[8];
static void *cb_data[8];
static int ncb = 0;
static unsigned int last_error = 0;
static int force_enabled = 0, running = 0;
static double force_cmd[3] = {0, 0, 0};
static pthread_t servo;
static pthread_mutex_t mu = PTHREAD_MUTEX_INITIALIZER;

static void *servo_loop(void *arg) {
    (void)arg;
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    while (running) {
        next.tv_nsec += 1000000;
        if (next.tv_nsec >= 1000000000) { next.tv_nsec -= 1000000000; next.tv_sec++; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
        pthread_mutex_lock(&mu);
        sh_tick(HAND_N_PER_MM);
        if (sh_unplugged) { double z[3] = {0, 0, 0}; sh_render(z, MAX_FORCE_N); }
        int n = ncb;
        pthread_mutex_unlock(&mu);
        for (int i = 0; i < n; i++) {
            if (cbs[i] && cbs[i](cb_data[i]) == 0) cbs[i] = NULL;   /* HD_CALLBACK_DONE */
        }
    }
    return NULL;
}

HHD hdInitDevice(const char *name) {
    (void)name;
    sh_read_control();
    if (sh_unplugged) { last_error = HD_COMM_ERROR; return HD_INVALID_HANDLE; }
    ncb = 0;
    return 0;
}
void hdDisableDevice(HHD h) { (void)h; ncb = 0; force_enabled = 0; }
HHD hdGetCurrentDevice(void) { return 0; }
void hdEnable(HDenum cap) { if (cap == HD_FORCE_OUTPUT) force_enabled = 1; }
void hdStartScheduler(void) {
    if (running) return;
    running = 1;
    pthread_create(&servo, NULL, servo_loop, NULL);
}
void hdStopScheduler(void) {
    if (!running) return;
    running = 0;
    pthread_join(servo, NULL);
}
unsigned long hdScheduleAsynchronous(HDSchedulerCallback cb, void *data, unsigned short prio) {
    (void)prio;
    pthread_mutex_lock(&mu);
    if (ncb < 8) { cbs[ncb] = cb; cb_data[ncb] = data; ncb++; }
    pthread_mutex_unlock(&mu);
    return (unsigned long)ncb;
}
void hdBeginFrame(HHD h) { (void)h; if (sh_unplugged) last_error = HD_COMM_ERROR; }
void hdEndFrame(HHD h) {
    (void)h;
    double z[3] = {0, 0, 0};
    pthread_mutex_lock(&mu);
    sh_render((force_enabled && !sh_unplugged) ? force_cmd : z, MAX_FORCE_N);
    pthread_mutex_unlock(&mu);
}
HDErrorInfo hdGetError(void) {
    HDErrorInfo e = {last_error, 0, 0};
    last_error = 0;
    return e;
}
void hdGetDoublev(HDenum code, double *v) {
    pthread_mutex_lock(&mu);
    if (code == HD_CURRENT_TRANSFORM) {          /* column-major 4x4: translation in 12..14 */
        memset(v, 0, 16 * sizeof(double));
        v[0] = v[5] = v[10] = v[15] = 1.0;
        v[12] = sh_pos[0]; v[13] = sh_pos[1]; v[14] = sh_pos[2];
    } else if (code == HD_CURRENT_POSITION) {
        v[0] = sh_pos[0]; v[1] = sh_pos[1]; v[2] = sh_pos[2];
    } else if (code == HD_NOMINAL_MAX_FORCE) {
        v[0] = MAX_FORCE_N;
    } else {
        last_error = HD_INVALID_ENUM;
    }
    pthread_mutex_unlock(&mu);
}
void hdGetIntegerv(HDenum code, int *v) { (void)code; v[0] = 0; }
void hdSetDoublev(HDenum code, const double *v) {
    if (code != HD_CURRENT_FORCE) { last_error = HD_INVALID_ENUM; return; }
    pthread_mutex_lock(&mu);
    force_cmd[0] = v[0]; force_cmd[1] = v[1]; force_cmd[2] = v[2];
    pthread_mutex_unlock(&mu);
}
const char *hdGetString(HDenum code) {
    return code == HD_DEVICE_VENDOR ? "cohaptic stand-in" : "Touch (stand-in libHD)";
}
